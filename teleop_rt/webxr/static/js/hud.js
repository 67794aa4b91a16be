// The operator's HUD: the same lines in the page (desktop) and on a head-locked
// panel in the headset.
import * as THREE from '../vendor/three/three.module.min.js';

function ms(v) {
  return v === null || v === undefined || !Number.isFinite(v) ? '-' : `${v.toFixed(1)} ms`;
}

// The HUD's lines from the page's state (window.teleop.state).
export function hudLines(s) {
  const lines = [];
  const mode = s.link !== 'open' ? (s.link === 'refused' ? 'refused' : 'connecting') : s.mode || 'waiting';
  lines.push(`${mode.toUpperCase()}${s.reason ? ' - ' + s.reason : ''}`);
  lines.push(`link ${ms(s.latencyMs)}  frame age ${ms(s.frameAgeMs)}  video ${s.videoFps.toFixed(0)} fps  xr ${s.renderFps.toFixed(0)} fps`);
  const rec = s.recording;
  lines.push(rec && rec.active ? `REC ${rec.mood ?? ''} ${rec.elapsed_s ?? 0} s (${rec.episodes ?? 0} saved)` : `not recording${rec ? ` (${rec.episodes ?? 0} saved)` : ''}: hold right trigger`);
  lines.push(`mood ${s.mood ?? 'none'}: B / right stick`);
  lines.push(`screen ${s.screen ? s.screen.mode : 'no video yet'}: Y toggles`);
  if (s.link === 'refused') lines.push(`refused: ${s.lastError ? s.lastError.reason : '?'} (check the token)`);
  else if (s.mode !== 'active') lines.push('press A to engage (re-centre)');
  else lines.push('grip: clutch  A: re-centre');
  if (s.lastError && s.link !== 'refused') lines.push(`rejected: ${s.lastError.reason} ${s.lastError.detail}`.slice(0, 90));
  return lines;
}

export class Hud {
  constructor(camera, element) {
    this.element = element;
    this.canvas = document.createElement('canvas');
    this.canvas.width = 1024;
    this.canvas.height = 300;
    this.ctx = this.canvas.getContext('2d');
    this.texture = new THREE.CanvasTexture(this.canvas);
    this.texture.colorSpace = THREE.SRGBColorSpace;
    const material = new THREE.MeshBasicMaterial({ map: this.texture, transparent: true, depthTest: false, toneMapped: false });
    this.panel = new THREE.Mesh(new THREE.PlaneGeometry(0.8, 0.234), material);
    this.panel.position.set(0, -0.42, -1.2); // below the screen, head-locked
    this.panel.rotation.x = -0.3;
    this.panel.renderOrder = 10;
    camera.add(this.panel);
    this.text = '';
  }

  update(state, inXR) {
    const lines = hudLines(state);
    const text = lines.join('\n');
    this.panel.visible = inXR;
    if (text === this.text) return;
    this.text = text;
    this.element.textContent = text;
    const c = this.ctx;
    c.clearRect(0, 0, this.canvas.width, this.canvas.height);
    c.fillStyle = 'rgba(0, 0, 0, 0.6)';
    c.fillRect(0, 0, this.canvas.width, this.canvas.height);
    c.font = '30px sans-serif';
    lines.forEach((line, i) => {
      c.fillStyle = i === 0 ? (state.mode === 'active' ? '#7f7' : '#fc6') : '#fff';
      c.fillText(line, 16, 40 + i * 40);
    });
    this.texture.needsUpdate = true;
  }
}
