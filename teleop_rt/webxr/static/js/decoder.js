// Decodes the frames' JPEGs off the main thread. In: {id, jpeg: ArrayBuffer}
// (transferred); out: {id, bitmap} (transferred) or {id, error}.
self.onmessage = async (event) => {
  const { id, jpeg } = event.data;
  try {
    // flipY: three.js does not flip ImageBitmaps itself.
    const bitmap = await createImageBitmap(new Blob([jpeg], { type: 'image/jpeg' }), { imageOrientation: 'flipY' });
    self.postMessage({ id, bitmap, decodedAt: performance.now() }, [bitmap]);
  } catch (err) {
    self.postMessage({ id, error: String(err) });
  }
};
