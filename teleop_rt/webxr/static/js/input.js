// The controllers: poses and the buttons of docs/webxr.md (xr-standard mapping:
// 0 trigger, 1 squeeze/grip, 3 thumbstick press, 4 A/X, 5 B/Y; axes 2/3 thumbstick).

export const MOODS = ['calm', 'angry', 'sad', 'happy', 'curious', 'fear', 'bored'];

function value(gamepad, i) {
  const b = gamepad && gamepad.buttons[i];
  return b ? b.value : 0;
}

function pressed(gamepad, i) {
  const b = gamepad && gamepad.buttons[i];
  return b ? b.pressed : false;
}

// One controller this XR frame. tracked: a pose whose position is measured, not
// estimated (emulatedPosition: the headset lost the controller and guesses);
// ignoreEmulated for IWER, which marks every space emulated.
export function readController(frame, source, refSpace, ignoreEmulated = false) {
  const space = source.gripSpace || source.targetRaySpace;
  const pose = space ? frame.getPose(space, refSpace) : null;
  const gp = source.gamepad;
  return {
    position: pose ? pose.transform.position : null,
    orientation: pose ? pose.transform.orientation : null,
    tracked: !!pose && (ignoreEmulated || !pose.emulatedPosition),
    trigger: value(gp, 0),
    grip: value(gp, 1),
    primary: pressed(gp, 4), // A (right), X (left)
    secondary: pressed(gp, 5), // B (right), Y (left)
    stickX: gp && gp.axes.length > 2 ? gp.axes[2] : 0,
  };
}

// Rising edges with hysteresis for the thumbstick.
export class Edges {
  constructor() {
    this.prev = {};
  }

  rise(key, now) {
    const was = !!this.prev[key];
    this.prev[key] = !!now;
    return !!now && !was;
  }

  stick(key, x) {
    const armed = this.prev[key] !== 'out';
    if (armed && Math.abs(x) > 0.7) {
      this.prev[key] = 'out';
      return Math.sign(x);
    }
    if (Math.abs(x) < 0.3) this.prev[key] = 'in';
    return 0;
  }
}

export function nextMood(mood, step) {
  const i = MOODS.indexOf(mood);
  if (i < 0) return step < 0 ? MOODS[MOODS.length - 1] : MOODS[0];
  return MOODS[(i + step + MOODS.length) % MOODS.length];
}
