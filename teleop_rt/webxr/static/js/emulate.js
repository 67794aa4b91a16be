// An emulated Quest 3 (Meta's IWER, vendored) for the browser tests, `teleop-rt
// demo --webxr` and `teleop-rt measure webxr`: loaded only with #emulate=quest3.
import { XRDevice, metaQuest3 } from '../vendor/iwer/iwer.module.min.js';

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
