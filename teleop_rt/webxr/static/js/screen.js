// The virtual screen: a quad that subtends the camera's field of view, placed per
// docs/video_stream.md "How a client places its screen".
import * as THREE from '../vendor/three/three.module.min.js';
import { screenQuaternionWebxr } from './convert.js';
import { FLAGS } from './frame.js';

export const SCREEN_DISTANCE_M = 2.0;

// The head poses the page sent, by seq (the last ~2 s at 90 Hz): step 2 needs the
// head of the sample the server named in the frame, not the head of now.
export class HeadHistory {
  constructor(capacity = 256) {
    this.capacity = capacity;
    this.bySeq = new Map();
  }

  push(seq, position, orientation) {
    this.bySeq.set(seq, { position: { ...position }, orientation: { ...orientation } });
    if (this.bySeq.size > this.capacity) this.bySeq.delete(this.bySeq.keys().next().value);
  }

  get(seq) {
    return this.bySeq.get(seq) ?? null;
  }
}

// Where the screen goes for this frame header. headNow: the head of this XR frame.
// Returns {mode, quaternion, position, headSeq, head} in WebXR axes.
export function placement(header, history, headNow, headLocked) {
  if (headLocked || header.flags & FLAGS.REPROJECTED) {
    // Step 4 (or the operator's choice): head-locked, q_diff ignored.
    return { mode: headLocked ? 'head-locked' : 'reprojected', quaternion: headNow.orientation, position: headNow.position, headSeq: null, head: headNow.orientation };
  }
  const past = header.operatorSeq >= 0 ? history.get(header.operatorSeq) : null;
  const head = past ?? headNow; // step 3 when the sample is unknown (or too old)
  return {
    mode: past ? 'compensated' : 'compensated (current head)',
    quaternion: screenQuaternionWebxr(head.orientation, header.qDiff),
    position: head.position,
    headSeq: past ? header.operatorSeq : null,
    head: head.orientation,
  };
}

const TINT = { none: 0xffffff, braked: 0xffc880, faulted: 0xff7070 };

export class VirtualScreen {
  constructor(scene) {
    this.rig = new THREE.Group(); // at the eye centre, oriented as the screen
    this.material = new THREE.MeshBasicMaterial({ color: TINT.none, toneMapped: false });
    this.mesh = new THREE.Mesh(new THREE.PlaneGeometry(1, 1), this.material);
    this.mesh.visible = false;
    this.rig.add(this.mesh);
    scene.add(this.rig);
    this.texture = null;
    this.size = null;
  }

  // Show a decoded frame; returns once the texture is on the GPU.
  setImage(renderer, bitmap) {
    const size = `${bitmap.width}x${bitmap.height}`;
    if (this.texture === null || this.size !== size) {
      if (this.texture) this.texture.dispose(); // three allocates immutable storage per size
      this.texture = new THREE.Texture(bitmap);
      this.texture.flipY = false; // flipped by the decoder (ImageBitmap)
      this.texture.colorSpace = THREE.SRGBColorSpace;
      this.texture.generateMipmaps = false;
      this.texture.minFilter = THREE.LinearFilter;
      this.material.map = this.texture;
      this.material.needsUpdate = true;
      this.size = size;
    } else {
      const old = this.texture.image;
      this.texture.image = bitmap;
      if (old && old !== bitmap && old.close) old.close();
    }
    this.texture.needsUpdate = true;
    renderer.initTexture(this.texture); // upload now, not at the next render
    this.mesh.visible = true;
  }

  // Step 1: the quad subtends the camera's field of view at SCREEN_DISTANCE_M.
  layout(header) {
    const d = SCREEN_DISTANCE_M;
    const { fx, fy, cx, cy } = header.intrinsics;
    this.mesh.scale.set((d * header.width) / fx, (d * header.height) / fy, 1);
    this.mesh.position.set((d * ((header.width - 1) / 2 - cx)) / fx, (-d * ((header.height - 1) / 2 - cy)) / fy, -d);
  }

  place(p) {
    this.rig.position.set(p.position.x, p.position.y, p.position.z);
    this.rig.quaternion.set(p.quaternion.x, p.quaternion.y, p.quaternion.z, p.quaternion.w);
  }

  tint(flags) {
    const key = flags & FLAGS.FAULTED ? 'faulted' : flags & FLAGS.BRAKED ? 'braked' : 'none';
    this.material.color.setHex(TINT[key]);
    return key;
  }
}
