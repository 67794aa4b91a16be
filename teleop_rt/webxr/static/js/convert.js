// Frame conversions of the WebXR page: the only place the page changes axes.
//
// WebXR reference spaces ('local-floor'): right-handed, x right, y up, z toward
// the viewer (the viewer looks along -z). The v1 wire (docs/operator_link.md):
// Unity's left-handed axes, x right, y up, z forward, origin on the floor. So
// WebXR -> Unity mirrors z: p -> (x, y, -z), q -> (-x, -y, z, w). Robot axes
// (REP-103, x forward, y left, z up) -> Unity: q -> (y, -z, -x, w)
// (kinematics.rotations.robot_quaternion_to_unity). Each map is conjugation by a
// fixed rotation (a mirror composed with a half turn), so it maps products to
// products: a composition may be done in any of the three frames.
// Python twins: kinematics/rotations.py (webxr_*_to_unity, robot_quaternion_to_unity).

export function webxrPositionToUnity(p) {
  return { x: p.x, y: p.y, z: -p.z };
}

export function webxrQuaternionToUnity(q) {
  return { x: -q.x, y: -q.y, z: q.z, w: q.w };
}

// The mirror is its own inverse.
export const unityPositionToWebxr = webxrPositionToUnity;
export const unityQuaternionToWebxr = webxrQuaternionToUnity;

export function robotQuaternionToUnity(q) {
  return { x: q.y, y: -q.z, z: -q.x, w: q.w };
}

export function unityQuaternionToRobot(q) {
  return { x: -q.z, y: q.x, z: -q.y, w: q.w };
}

// Hamilton product a * b (b applied first), components {x, y, z, w}.
export function multiply(a, b) {
  return {
    x: a.w * b.x + a.x * b.w + a.y * b.z - a.z * b.y,
    y: a.w * b.y - a.x * b.z + a.y * b.w + a.z * b.x,
    z: a.w * b.z + a.x * b.y - a.y * b.x + a.z * b.w,
    w: a.w * b.w - a.x * b.x - a.y * b.y - a.z * b.z,
  };
}

export function normalize(q) {
  const n = Math.hypot(q.x, q.y, q.z, q.w);
  if (!(n > 0) || !Number.isFinite(n)) throw new RangeError('quaternion of zero or non-finite norm');
  return { x: q.x / n, y: q.y / n, z: q.z / n, w: q.w / n };
}

// Angle [deg] of the rotation taking a to b.
export function angleDeg(a, b) {
  const d = Math.abs(a.x * b.x + a.y * b.y + a.z * b.z + a.w * b.w) / (Math.hypot(a.x, a.y, a.z, a.w) * Math.hypot(b.x, b.y, b.z, b.w));
  return (2 * Math.acos(Math.min(1, d)) * 180) / Math.PI;
}

// docs/video_stream.md "How a client places its screen", step 2, in WebXR axes:
// q_screen_world = q_head_world(operator_seq) * ToUnity(q_diff), mirrored into WebXR.
export function screenQuaternionWebxr(headWebxr, qDiffRobot) {
  return normalize(multiply(headWebxr, unityQuaternionToWebxr(robotQuaternionToUnity(qDiffRobot))));
}

function pose(p, q) {
  return {
    position: webxrPositionToUnity(p),
    orientation: webxrQuaternionToUnity(normalize(q)),
  };
}

// A v1 sample (docs/operator_link.md) from poses in the WebXR reference space.
// head: {position, orientation}; left/right: null or {position, orientation,
// tracked, trigger, grip}; mood: one of the seven or null.
export function buildSample(seq, sentNs, head, left, right, mood, recentre) {
  const sample = {
    type: 'sample',
    seq,
    sent_ns: sentNs,
    head: { ...pose(head.position, head.orientation), tracked: head.tracked !== false },
  };
  for (const [side, c] of [['left', left], ['right', right]]) {
    if (!c) continue;
    sample[side] = {
      ...pose(c.position, c.orientation),
      tracked: c.tracked !== false,
      trigger: clamp01(c.trigger),
      grip: clamp01(c.grip),
    };
  }
  sample.mood = mood ?? null;
  sample.buttons = { recentre: !!recentre };
  return sample;
}

function clamp01(v) {
  const x = Number(v);
  return Number.isFinite(x) ? Math.min(1, Math.max(0, x)) : 0;
}
