"""An emulated Quest in headless Chromium: the WebXR page driven by Playwright and IWER.

Used by the browser tests, ``teleop-rt demo --webxr`` and ``teleop-rt measure
webxr``. The browser is the system's Chromium (Debian's ``chromium``; Playwright
never downloads one): :func:`find_chromium`. The page loads with
``#emulate=quest3``, which installs Meta's IWER (vendored) in place of the
browser's WebXR; every pose here is in WebXR axes (``local-floor``: x right,
y up, z toward the viewer), as a headset reports them.

Needs the ``playwright`` Python package (the ``dev`` extra).
"""

from __future__ import annotations

import math
import os
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from playwright.sync_api import Browser, Playwright

Vec = tuple[float, float, float]
Quat = tuple[float, float, float, float]

#: Chromium flags: software WebGL (no GPU in CI), and no throttling of a page nobody looks at.
CHROMIUM_ARGS = (
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
    "--disable-background-timer-throttling",
    "--disable-renderer-backgrounding",
    "--disable-backgrounding-occluded-windows",
    "--no-sandbox",  # CI runs as root, where Chromium's sandbox refuses to start
)


def find_chromium() -> str | None:
    """The system Chromium: ``$TELEOP_RT_CHROMIUM``, else ``chromium`` / ``chromium-browser`` / ``google-chrome`` on PATH."""
    env = os.environ.get("TELEOP_RT_CHROMIUM")
    if env:
        return env if Path(env).is_file() else None
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    return None


def yaw_quaternion(yaw_rad: float) -> Quat:
    """A head turn about WebXR's up axis (positive: to the left)."""
    return (0.0, math.sin(yaw_rad / 2), 0.0, math.cos(yaw_rad / 2))


class EmulatedHeadset:
    """One headless Chromium tab with the page and an emulated Quest 3.

    Args:
        base_url: the page, ``https://127.0.0.1:PORT/``.
        token: put in the URL fragment (never sent to the server in a request).
        emulate: install IWER (False: the desktop mode, no headset).
        viewport: the window (and, emulated, the headset view) size.
        share: open this tab in another headset's browser (its own context:
            storage and all) instead of starting a browser; closing it closes
            only the tab.
    """

    def __init__(
        self,
        base_url: str,
        token: str,
        emulate: bool = True,
        viewport: tuple[int, int] = (960, 720),
        chromium: str | None = None,
        share: EmulatedHeadset | None = None,
    ) -> None:
        self._owner = share is None
        self._pw: Playwright
        self.browser: Browser
        if share is not None:
            self._pw, self.browser = share._pw, share.browser
        else:
            from playwright.sync_api import sync_playwright

            executable = chromium or find_chromium()
            if executable is None:
                raise FileNotFoundError("no Chromium found (apt-get install chromium, or set TELEOP_RT_CHROMIUM)")
            self._pw = sync_playwright().start()
        try:
            if self._owner:
                self.browser = self._pw.chromium.launch(executable_path=executable, headless=True, args=list(CHROMIUM_ARGS))
            self.context = self.browser.new_context(ignore_https_errors=True, viewport={"width": viewport[0], "height": viewport[1]})
            self.page = self.context.new_page()
            self.console: list[str] = []
            self.page.on("console", lambda m: self.console.append(f"{m.type}: {m.text}"))
            self.page.on("pageerror", lambda e: self.console.append(f"pageerror: {e}"))
            fragment = f"token={token}" + ("&emulate=quest3" if emulate else "")
            self.page.goto(f"{base_url}#{fragment}")
            self.page.wait_for_function("() => window.teleop !== undefined", timeout=60_000)
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------ page

    def state(self) -> dict[str, Any]:
        """The page's ``window.teleop.state`` (a copy)."""
        return self.page.evaluate("() => window.teleop.state")

    def wait_for(self, js_predicate: str, timeout_s: float = 60.0) -> None:
        """Wait until ``js_predicate`` (a JS expression over ``s``, the state) is true."""
        self.page.wait_for_function(f"() => {{ const s = window.teleop.state; return !!({js_predicate}); }}", timeout=timeout_s * 1e3)

    def enter_vr(self) -> None:
        """Click "Enter VR" and wait for the session."""
        self.page.click("#enter-vr", timeout=60_000)
        self.wait_for("s.xr === 'immersive-vr'")

    def screenshot(self, path: Path) -> Path:
        """The emulated headset's view: the page's WebGL canvas as a PNG.

        Read back from the canvas (its drawing buffer is kept), not a page
        screenshot, which stalls the page's frames for a second or more on a
        loaded machine, long enough for the runtime to call the input stale.
        """
        import base64

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        url = self.page.evaluate("() => document.querySelector('canvas').toDataURL('image/png')")
        path.write_bytes(base64.b64decode(url.split(",", 1)[1]))
        return path

    # ------------------------------------------------------------ emulated device (WebXR axes)

    def set_head(self, position: Vec | None = None, orientation: Quat | None = None) -> None:
        self.page.evaluate("([p, q]) => window.teleopEmulator.setHead(p, q)", [_v(position), _q(orientation)])

    def set_controller(self, hand: str, position: Vec | None = None, orientation: Quat | None = None) -> None:
        self.page.evaluate("([h, p, q]) => window.teleopEmulator.setController(h, p, q)", [hand, _v(position), _q(orientation)])

    def set_button(self, hand: str, button: str, value: float) -> None:
        """IWER's button ids: ``trigger``, ``squeeze``, ``thumbstick``, ``a-button``, ``b-button``, ``x-button``, ``y-button``."""
        self.page.evaluate("([h, b, v]) => window.teleopEmulator.setButton(h, b, v)", [hand, button, float(value)])

    def set_stick(self, hand: str, x: float, y: float = 0.0) -> None:
        self.page.evaluate("([h, x, y]) => window.teleopEmulator.setStick(h, x, y)", [hand, float(x), float(y)])

    def frames(self, n: int = 1, timeout_s: float = 60.0) -> int:
        """Wait for ``n`` more rendered XR frames; returns the page's XR frame count.

        Raises:
            playwright.sync_api.Error: no such frames within ``timeout_s`` (a hang guard).
        """
        return int(self.page.evaluate("([n, t]) => window.teleopEmulator.frames(n, t)", [int(n), float(timeout_s) * 1e3]))

    def press(self, hand: str, button: str, frames: int = 3) -> None:
        """Hold a button for a few XR frames, then release it."""
        self.set_button(hand, button, 1.0)
        self.frames(frames)
        self.set_button(hand, button, 0.0)
        self.frames(frames)

    def close(self) -> None:
        """Close the tab; the browser too when this headset started it."""
        closers = [getattr(self, "context", None)] + ([getattr(self, "browser", None)] if self._owner else [])
        for closer in closers:
            if closer is not None:
                try:
                    closer.close()
                except Exception:  # noqa: BLE001 - best effort at teardown
                    pass
        if self._owner:
            try:
                self._pw.stop()
            except Exception:  # noqa: BLE001
                pass

    def __enter__(self) -> EmulatedHeadset:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _v(p: Vec | None) -> dict[str, float] | None:
    return None if p is None else {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def _q(q: Quat | None) -> dict[str, float] | None:
    return None if q is None else {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}


def wait_until(predicate: Any, timeout_s: float, period_s: float = 0.05) -> bool:
    """Poll ``predicate()`` until true or ``timeout_s`` (a hang guard, not a timing assert)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return bool(predicate())
