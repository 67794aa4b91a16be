// An emulated Quest 3 (Meta's IWER, vendored) for the browser tests, `teleop-rt
// demo --webxr` and `teleop-rt measure webxr`: loaded only with #emulate=quest3.
import { XRDevice, metaQuest3 } from '../vendor/iwer/iwer.module.min.js';

// IWER reads the clear colour, depth and stencil back (gl.getParameter) at every
// frame to restore them after its own clear; each read is a synchronous round trip
// to the GPU process, which with software WebGL waits for the frame: 84 % of the
// page's main thread in a profile. Answer those three from a shadow of what was
// set (exactly the GL state: nothing else changes them), emulation only.
for (const proto of [WebGLRenderingContext.prototype, globalThis.WebGL2RenderingContext?.prototype].filter(Boolean)) {
  const shadow = new WeakMap();
  const state = (gl) => shadow.get(gl) ?? shadow.set(gl, { color: new Float32Array([0, 0, 0, 0]), depth: 1, stencil: 0 }).get(gl);
  const { clearColor, clearDepth, clearStencil, getParameter } = proto;
  proto.clearColor = function (r, g, b, a) {
    state(this).color = new Float32Array([r, g, b, a]);
    return clearColor.call(this, r, g, b, a);
  };
  proto.clearDepth = function (d) {
    state(this).depth = Math.min(1, Math.max(0, d));
    return clearDepth.call(this, d);
  };
  proto.clearStencil = function (s) {
    state(this).stencil = s;
    return clearStencil.call(this, s);
  };
  proto.getParameter = function (pname) {
    if (pname === this.COLOR_CLEAR_VALUE) return new Float32Array(state(this).color);
    if (pname === this.DEPTH_CLEAR_VALUE) return state(this).depth;
    if (pname === this.STENCIL_CLEAR_VALUE) return state(this).stencil;
    return getParameter.call(this, pname);
  };
}

const device = new XRDevice(metaQuest3);
device.installRuntime({ forceInstall: true });
device.position.set(0, 1.6, 0);
for (const [hand, x] of [['left', -0.25], ['right', 0.25]]) {
  const c = device.controllers[hand];
  if (c) c.position.set(x, 1.1, -0.35);
}

let frames = 0;
const waiters = [];
window.addEventListener('teleop-xr-frame', () => {
  frames += 1;
  while (waiters.length && waiters[0].at <= frames) waiters.shift().resolve(frames);
});

function set(target, p, q) {
  if (p) target.position.set(p.x, p.y, p.z);
  if (q) target.quaternion.set(q.x, q.y, q.z, q.w);
}

// Everything in WebXR axes ('local-floor'), as the headset reports them.
window.teleopEmulator = Object.freeze({
  device,
  setHead: (p, q) => set(device, p, q),
  setController: (hand, p, q) => set(device.controllers[hand], p, q),
  setButton: (hand, id, value) => device.controllers[hand].updateButtonValue(id, value),
  setStick: (hand, x, y) => device.controllers[hand].updateAxes('thumbstick', x, y),
  // Resolves after n more XR frames have been rendered by the page; rejects after timeoutMs.
  frames: (n = 1, timeoutMs = 60000) =>
    new Promise((resolve, reject) => {
      waiters.push({ at: frames + n, resolve });
      setTimeout(() => reject(new Error(`no ${n} XR frames within ${timeoutMs} ms (at frame ${frames})`)), timeoutMs);
    }),
  get frameCount() {
    return frames;
  },
});
