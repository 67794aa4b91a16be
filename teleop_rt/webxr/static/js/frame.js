// Reader of the binary video frame header (docs/video_stream.md "Binary frame").
// Twin of video.packet.parse_frame: refuses what it refuses.

export const MAGIC = 'TRVF';
export const VERSION = 1;
export const HEADER_SIZE = 136;
export const PAYLOAD_JPEG = 1;

export const FLAGS = {
  BRAKED: 1 << 0,
  FAULTED: 1 << 1,
  REPROJECTED: 1 << 2,
  ORIENTATION_HELD: 1 << 3,
  EXTRAPOLATED: 1 << 4,
  RATE_LIMITED: 1 << 5,
  ANGLE_LIMITED: 1 << 6,
  NO_OPERATOR: 1 << 7,
};

export function flagNames(flags) {
  return Object.entries(FLAGS).filter(([, bit]) => flags & bit).map(([name]) => name);
}

function quat(view, offset, name) {
  const q = {
    x: view.getFloat32(offset, true),
    y: view.getFloat32(offset + 4, true),
    z: view.getFloat32(offset + 8, true),
    w: view.getFloat32(offset + 12, true),
  };
  const n = Math.hypot(q.x, q.y, q.z, q.w);
  if (!Number.isFinite(n) || Math.abs(n - 1) > 1e-3) throw new RangeError(`${name} is not a unit quaternion (norm ${n})`);
  return { x: q.x / n, y: q.y / n, z: q.z / n, w: q.w / n };
}

// Parse the header of one binary message (an ArrayBuffer). Returns the fields and
// the payload's byte range; throws RangeError on anything malformed.
export function parseFrameHeader(buffer) {
  if (!(buffer instanceof ArrayBuffer)) throw new TypeError('a frame is an ArrayBuffer');
  if (buffer.byteLength < HEADER_SIZE) throw new RangeError(`frame of ${buffer.byteLength} bytes is shorter than the header`);
  const view = new DataView(buffer);
  const magic = String.fromCharCode(view.getUint8(0), view.getUint8(1), view.getUint8(2), view.getUint8(3));
  if (magic !== MAGIC) throw new RangeError(`bad magic ${JSON.stringify(magic)}`);
  const version = view.getUint16(4, true);
  if (version !== VERSION) throw new RangeError(`unsupported frame version ${version}`);
  const headerSize = view.getUint16(6, true);
  const payloadSize = view.getUint32(12, true);
  if (headerSize < HEADER_SIZE || headerSize + payloadSize !== buffer.byteLength) {
    throw new RangeError(`inconsistent sizes: header ${headerSize} + payload ${payloadSize} != ${buffer.byteLength}`);
  }
  const payloadFormat = view.getUint8(60);
  if (payloadFormat !== PAYLOAD_JPEG) throw new RangeError(`unknown payload format ${payloadFormat}`);
  const intrinsics = [0, 1, 2, 3].map((i) => view.getFloat32(64 + 4 * i, true));
  const width = view.getUint16(56, true);
  const height = view.getUint16(58, true);
  if (!(width > 0 && height > 0) || !intrinsics.every(Number.isFinite) || !(intrinsics[0] > 0 && intrinsics[1] > 0)) {
    throw new RangeError('bad image size or intrinsics');
  }
  const rawAngleDeg = view.getFloat32(128, true);
  if (!Number.isFinite(rawAngleDeg)) throw new RangeError('non-finite raw_angle_deg');
  return {
    version,
    headerSize,
    flags: view.getUint32(8, true),
    payloadSize,
    frameId: Number(view.getBigUint64(16, true)),
    captureNs: view.getBigInt64(24, true),
    sendNs: view.getBigInt64(32, true),
    operatorSentNs: view.getBigInt64(40, true),
    operatorSeq: Number(view.getBigInt64(48, true)),
    width,
    height,
    intrinsics: { fx: intrinsics[0], fy: intrinsics[1], cx: intrinsics[2], cy: intrinsics[3] },
    qRobot: quat(view, 80, 'q_robot'),
    qOperator: quat(view, 96, 'q_operator'),
    qDiff: quat(view, 112, 'q_diff'),
    rawAngleDeg,
  };
}

export function headerHex(buffer, size = HEADER_SIZE) {
  return Array.from(new Uint8Array(buffer, 0, size), (b) => b.toString(16).padStart(2, '0')).join('');
}
