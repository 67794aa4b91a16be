// The WebXR operator page (docs/webxr.md): connects to the operator link on this
// origin, streams v1 samples at the XR frame rate, shows the compensated video.
import * as THREE from '../vendor/three/three.module.min.js';
import { buildSample, webxrQuaternionToUnity } from './convert.js';
import { flagNames, FLAGS, headerHex, parseFrameHeader } from './frame.js';
import { Hud } from './hud.js';
import { Edges, nextMood, readController } from './input.js';
import { Link, realtimeNs } from './link.js';
import { HeadHistory, placement, VirtualScreen } from './screen.js';

const TOKEN_KEY = 'teleop-rt.token';
const $ = (id) => document.getElementById(id);

// ---------------------------------------------------------------- fragment: token, emulation
const fragment = new URLSearchParams(location.hash.slice(1));
const EMULATED = !!fragment.get('emulate');
if (EMULATED) await import('./emulate.js');
if (fragment.get('token')) {
  localStorage.setItem(TOKEN_KEY, fragment.get('token'));
  fragment.delete('token'); // out of the address bar and history
  history.replaceState(null, '', location.pathname + (fragment.toString() ? '#' + fragment.toString() : ''));
}

// ---------------------------------------------------------------- state (read-only outside: window.teleop.state)
const S = {
  link: 'idle',
  mode: null,
  reason: '',
  latencyMs: null,
  frameAgeMs: null,
  videoFps: 0,
  renderFps: 0,
  recording: null,
  mood: null,
  headLocked: false,
  xr: null, // 'immersive-vr' | 'immersive-ar' | null (desktop)
  seq: -1,
  samplesSent: 0,
  samplesSkipped: 0,
  lastError: null,
  errors: {},
  frames: 0,
  badFrames: 0,
  decodeErrors: 0,
  lastFrameId: null,
  frame: null, // the header of the frame on the screen
  lastHeaderHex: null,
  flags: 0,
  flagNames: [],
  tint: 'none',
  banner: '',
  screen: null, // {mode, quaternion (WebXR), quaternionUnity, position, headSeq, head, frameId}
  frameToTextureMs: [], // receive -> texture on the GPU, the newest 300
  tickMs: [], // the page's work per rendered frame (poses, sample, placement, HUD, render call), the newest 120
  robotHead: null,
};
const recentFrames = [];
// For `teleop-rt measure webxr`: what was sent and received when, on the page's realtime clock [ns].
const LOG_CAP = 30000;
// sends: [seq, sent_ns]; received: [received_ns, operator_seq] of every frame that arrived;
// frames: [received_ns, operator_seq, frame_id, receive_to_texture_ms] of every frame shown
const LOG = { sends: [], received: [], frames: [] };
function logPush(list, row) {
  if (list.length < LOG_CAP) list.push(row);
}
const recentRenders = [];

function snapshot() {
  return JSON.parse(JSON.stringify({ ...S, errors: { ...S.errors } }, (k, v) => (typeof v === 'bigint' ? v.toString() : v)));
}
Object.defineProperty(window, 'teleop', {
  value: Object.freeze({
    get state() {
      return snapshot();
    },
    log: () => ({ sends: LOG.sends.slice(), received: LOG.received.slice(), frames: LOG.frames.slice() }),
  }),
});

// ---------------------------------------------------------------- three.js scene
const renderer = new THREE.WebGLRenderer({ antialias: false, alpha: true, preserveDrawingBuffer: true }); // alpha: passthrough AR
renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
renderer.setSize(window.innerWidth, window.innerHeight);
renderer.xr.enabled = true;
renderer.xr.setReferenceSpaceType('local-floor');
document.body.appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x202428);
const grid = new THREE.GridHelper(10, 20, 0x556070, 0x333a44); // a floor: the world the screen is fixed in
scene.add(grid);
const camera = new THREE.PerspectiveCamera(70, window.innerWidth / window.innerHeight, 0.05, 50);
camera.position.set(0, 1.6, 0);
scene.add(camera);
const screen = new VirtualScreen(scene);
const hud = new Hud(camera, $('hud'));
const headHistory = new HeadHistory();
window.addEventListener('resize', () => {
  camera.aspect = window.innerWidth / window.innerHeight;
  camera.updateProjectionMatrix();
  renderer.setSize(window.innerWidth, window.innerHeight);
});

// ---------------------------------------------------------------- the link
let link = null;
let pendingFrame = null; // newest frame waiting for the decoder (older ones are dropped)
let decoding = null;
const decoder = new Worker(new URL('./decoder.js', import.meta.url));

function connect(token) {
  if (link) link.close();
  const url = `wss://${location.host}/`;
  link = new Link(url, token, `teleop-rt webxr page (${navigator.userAgent.slice(0, 60)})`);
  link.addEventListener('state', () => {
    S.link = link.state;
    S.lastError = link.lastError;
    if (link.state === 'refused') {
      if (['bad token', 'no token configured'].includes(link.lastError && link.lastError.reason)) localStorage.removeItem(TOKEN_KEY);
      $('token-form').hidden = false;
      showError(`refused: ${link.lastError ? link.lastError.reason : ''}`);
    } else if (link.state === 'replaced') {
      showError('another operator connection took over; reload to take it back');
    } else if (link.state === 'open') {
      $('token-form').hidden = true;
      showError('');
    }
  });
  link.addEventListener('rejected', (e) => {
    S.lastError = e.detail;
    S.errors = { ...link.errors };
    showError(`rejected: ${e.detail.reason}: ${e.detail.detail}`);
  });
  link.addEventListener('status', (e) => {
    const m = e.detail;
    S.mode = m.mode ?? S.mode;
    S.reason = m.reason ?? '';
    if (m.recording) S.recording = m.recording;
  });
  link.addEventListener('robot_head', (e) => {
    S.robotHead = { orientation: e.detail.orientation, braked: e.detail.braked, faulted: e.detail.faulted };
  });
  link.addEventListener('frame', (e) => onFrame(e.detail));
  link.connect();
}

function onFrame({ buffer, receivedAt, receivedNs }) {
  let header;
  try {
    header = parseFrameHeader(buffer);
  } catch (err) {
    S.badFrames += 1;
    return;
  }
  recentFrames.push(receivedAt);
  logPush(LOG.received, [receivedNs, header.operatorSeq]);
  pendingFrame = { header, buffer, receivedAt, receivedNs };
  if (!decoding) decodeNext();
}

function decodeNext() {
  const item = pendingFrame;
  pendingFrame = null;
  if (!item) return;
  decoding = item;
  const jpeg = item.buffer.slice(item.header.headerSize); // transferred to the worker
  decoder.postMessage({ id: item.header.frameId, jpeg }, [jpeg]);
}

decoder.onmessage = (e) => {
  const item = decoding;
  decoding = null;
  if (e.data.error || !item) {
    S.decodeErrors += 1;
  } else {
    showFrame(item, e.data.bitmap);
  }
  decodeNext();
};

function showFrame(item, bitmap) {
  const h = item.header;
  screen.layout(h);
  screen.setImage(renderer, bitmap);
  const dt = performance.now() - item.receivedAt;
  logPush(LOG.frames, [item.receivedNs, h.operatorSeq, h.frameId, dt]);
  S.frameToTextureMs.push(dt);
  if (S.frameToTextureMs.length > 300) S.frameToTextureMs.shift();
  S.frames += 1;
  S.frame = h;
  S.lastFrameId = h.frameId;
  S.lastHeaderHex = headerHex(item.buffer, h.headerSize);
  S.flags = h.flags;
  S.flagNames = flagNames(h.flags);
  S.tint = screen.tint(h.flags);
  // frame age on the client's clock: receive - capture (server clock, through the ping offset)
  S.frameAgeMs = link ? (item.receivedNs - (Number(h.captureNs) - link.offsetNs)) / 1e6 : null;
  const banner = h.flags & FLAGS.FAULTED ? 'ROBOT FAULTED: braked' : h.flags & FLAGS.BRAKED ? 'robot braked: press A to engage' : '';
  S.banner = banner;
  $('banner').textContent = banner;
  $('banner').hidden = !banner;
  $('banner').className = h.flags & FLAGS.FAULTED ? 'faulted' : 'braked';
}

let errorTimer = null;
function showError(text) {
  const el = $('error');
  el.textContent = text;
  el.hidden = !text;
  clearTimeout(errorTimer);
  if (text && link && link.state === 'open') errorTimer = setTimeout(() => (el.hidden = true), 5000);
}

// ---------------------------------------------------------------- input: headset, controllers, desktop
const edges = new Edges();
const desktop = { yaw: 0, pitch: 0, recentre: false, dragging: false };
let episodeOn = false; // desktop only: the headset records with the right trigger

function toggleLocked() {
  S.headLocked = !S.headLocked;
  $('toggle-locked').textContent = `Screen: ${S.headLocked ? 'head-locked' : 'compensated'} (Y / L)`;
}
$('toggle-locked').addEventListener('click', toggleLocked);
$('engage').addEventListener('pointerdown', () => (desktop.recentre = true));
$('engage').addEventListener('pointerup', () => (desktop.recentre = false));
window.addEventListener('keydown', (e) => {
  if (e.target instanceof HTMLInputElement) return;
  if (e.code === 'Space') desktop.recentre = true;
  else if (e.code === 'KeyM') S.mood = nextMood(S.mood, e.shiftKey ? -1 : 1);
  else if (e.code === 'KeyL') toggleLocked();
  else if (e.code === 'KeyR' && link) {
    episodeOn = !episodeOn;
    link.send(episodeOn ? { type: 'episode', action: 'start', ...(S.mood ? { mood: S.mood } : {}) } : { type: 'episode', action: 'stop' });
  }
});
window.addEventListener('keyup', (e) => {
  if (e.code === 'Space') desktop.recentre = false;
});
renderer.domElement.addEventListener('pointerdown', (e) => {
  desktop.dragging = true;
  desktop.x = e.clientX;
  desktop.y = e.clientY;
});
window.addEventListener('pointerup', () => (desktop.dragging = false));
window.addEventListener('pointermove', (e) => {
  if (!desktop.dragging || renderer.xr.isPresenting) return;
  desktop.yaw -= (e.clientX - desktop.x) * 0.005;
  desktop.pitch = Math.max(-1.4, Math.min(1.4, desktop.pitch - (e.clientY - desktop.y) * 0.005));
  desktop.x = e.clientX;
  desktop.y = e.clientY;
});

function controllers(frame, refSpace) {
  const out = { left: null, right: null };
  for (const source of frame.session.inputSources) {
    if (source.handedness !== 'left' && source.handedness !== 'right') continue;
    const c = readController(frame, source, refSpace, EMULATED);
    if (c.position) out[source.handedness] = c;
  }
  return out;
}

// ---------------------------------------------------------------- per rendered frame
function tick(time, frame) {
  const tickStart = performance.now();
  let head;
  let hands = { left: null, right: null };
  let recentre = false;
  if (frame) {
    const refSpace = renderer.xr.getReferenceSpace();
    const viewer = frame.getViewerPose(refSpace);
    if (viewer) head = { position: viewer.transform.position, orientation: viewer.transform.orientation, tracked: EMULATED || !viewer.emulatedPosition };
    hands = controllers(frame, refSpace);
    const r = hands.right;
    const l = hands.left;
    recentre = !!(r && r.primary);
    if (r) {
      if (edges.rise('b', r.secondary)) S.mood = nextMood(S.mood, 1);
      const step = edges.stick('stick', r.stickX);
      if (step) S.mood = nextMood(S.mood, step);
    }
    if (l && edges.rise('y', l.secondary)) toggleLocked();
  } else {
    camera.quaternion.setFromEuler(new THREE.Euler(desktop.pitch, desktop.yaw, 0, 'YXZ'));
    head = { position: camera.position, orientation: camera.quaternion, tracked: true };
    recentre = desktop.recentre;
  }
  if (head) {
    const position = { x: head.position.x, y: head.position.y, z: head.position.z };
    const orientation = { x: head.orientation.x, y: head.orientation.y, z: head.orientation.z, w: head.orientation.w };
    if (link && link.open) {
      if (link.buffered > 65536) {
        S.samplesSkipped += 1; // the socket is backed up: never queue stale poses
      } else {
        S.seq += 1;
        headHistory.push(S.seq, position, orientation);
        const sentNs = realtimeNs();
        link.send(buildSample(S.seq, sentNs, { position, orientation, tracked: head.tracked }, hands.left, hands.right, S.mood, recentre));
        logPush(LOG.sends, [S.seq, sentNs]);
        S.samplesSent += 1;
      }
    }
    if (S.frame) {
      const p = placement(S.frame, headHistory, { position, orientation }, S.headLocked);
      screen.place(p);
      S.screen = { ...p, quaternionUnity: webxrQuaternionToUnity(p.quaternion), frameId: S.frame.frameId, operatorSeq: S.frame.operatorSeq, headerHex: S.lastHeaderHex };
    }
  }
  recentRenders.push(time);
  const now = performance.now();
  while (recentRenders.length && recentRenders[0] < time - 1000) recentRenders.shift();
  while (recentFrames.length && recentFrames[0] < now - 1000) recentFrames.shift();
  S.renderFps = recentRenders.length;
  S.videoFps = recentFrames.length;
  if (link) S.latencyMs = link.latencyMs();
  S.xr = renderer.xr.isPresenting ? S.xr : null;
  hud.update(S, renderer.xr.isPresenting);
  renderer.render(scene, camera);
  S.tickMs.push(performance.now() - tickStart);
  if (S.tickMs.length > 120) S.tickMs.shift();
  if (frame) window.dispatchEvent(new Event('teleop-xr-frame'));
}
renderer.setAnimationLoop(tick);

// ---------------------------------------------------------------- XR sessions
const background = scene.background;

async function enter(mode) {
  const session = await navigator.xr.requestSession(mode, { requiredFeatures: ['local-floor'] });
  const passthrough = mode === 'immersive-ar';
  scene.background = passthrough ? null : background; // the room shows through where nothing is drawn
  grid.visible = !passthrough;
  session.addEventListener('end', () => {
    S.xr = null;
    scene.background = background;
    grid.visible = true;
  });
  await renderer.xr.setSession(session);
  S.xr = mode; // once presenting
}

async function offerXR() {
  if (!navigator.xr) return;
  for (const [mode, id] of [['immersive-vr', 'enter-vr'], ['immersive-ar', 'enter-ar']]) {
    try {
      if (await navigator.xr.isSessionSupported(mode)) {
        $(id).hidden = false;
        $(id).onclick = () => enter(mode).catch((err) => showError(`cannot enter ${mode}: ${err.message}`));
      }
    } catch {
      /* not offered */
    }
  }
}
offerXR();

// ---------------------------------------------------------------- token
$('token-form').addEventListener('submit', (e) => {
  e.preventDefault();
  const token = $('token').value.trim();
  if (!token) return;
  localStorage.setItem(TOKEN_KEY, token);
  $('token').value = '';
  connect(token);
});
const stored = localStorage.getItem(TOKEN_KEY);
if (stored) connect(stored);
else $('token-form').hidden = false;
