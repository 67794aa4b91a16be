"""How a raw camera frame crosses Zenoh between two processes: ``python -m teleop_rt.measure.video_transport``.

The stand-in hands its 640x480 ``image_raw`` to the video process through Zenoh
(docs/video_stream.md, "The video process"). Three ways, interleaved frame by
frame in one run, each a real ``sensor_msgs/Image`` from
:class:`drivers.imaging.RawImageTemplate`:

- ``explicit_shm``: the message written into a buffer of the publisher's Zenoh
  shared memory and that buffer put (what the stand-in does);
- ``implicit_shm``: the message put as bytes on a session with shared memory on
  (Zenoh copies it into its own pool: what the stand-in did before);
- ``tcp``: the same bytes on sessions with shared memory off (loopback TCP).

A child process subscribes (the video process's decode: ``to_bytes`` and
:func:`drivers.protocol.decode_image`) and reports, per way, put -> the
subscriber has the decoded image [ms] (monotonic stamps, one machine) and how
many came through shared memory; the publisher reports the time of its own
put (writing the message included). Not a budget: the diagnostic behind the
stand-in's choice; the machine is shared, so ``uptime``'s load is printed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from typing import Any

import numpy as np
import zenoh

from drivers.imaging import RawImageTemplate
from drivers.protocol import Attachment, decode_image, sample_attachment
from drivers.testing import free_port
from kinematics.support.samples import summarise

KINDS = ("explicit_shm", "implicit_shm", "tcp")
KEY = "teleop/measure/video_transport"


def _session(listen: str | None, connect: str | None, shm: bool) -> zenoh.Session:
    cfg: dict[str, Any] = {"mode": "peer", "scouting": {"multicast": {"enabled": False}}, "transport": {"shared_memory": {"enabled": shm}}}
    cfg["listen"] = {"endpoints": [listen] if listen else []}
    cfg["connect"] = {"endpoints": [connect] if connect else []}
    return zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))


def _summary(values_ns: list[int]) -> str:
    if not values_ns:
        return "none"
    s = summarise(np.asarray(values_ns, dtype=np.float64) / 1e6)
    return f"median {s.median:.3f} / p99 {s.p99:.3f} ms (n {s.n})"


def subscriber(shm_port: int, tcp_port: int, seconds: float) -> None:
    """The child: hear both sessions for ``seconds``, print one JSON line of the delays by way."""
    delays: dict[str, list[int]] = {k: [] for k in KINDS}
    via_shm = dict.fromkeys(KINDS, 0)

    def on_sample(sample: zenoh.Sample) -> None:
        shm = sample.payload.as_shm() is not None
        msg = decode_image(sample.payload.to_bytes())  # as the video process does
        now = time.monotonic_ns()
        att = sample_attachment(sample)
        if att is None or not 0 <= att.seq < len(KINDS):
            return
        kind = KINDS[att.seq]
        delays[kind].append(now - att.send_time_ns)  # here: the monotonic time the put began
        via_shm[kind] += int(shm)
        del msg

    sessions = [_session(None, f"tcp/127.0.0.1:{shm_port}", True), _session(None, f"tcp/127.0.0.1:{tcp_port}", False)]
    subs = [s.declare_subscriber(KEY, on_sample) for s in sessions]
    print("ready", flush=True)
    time.sleep(seconds)
    for sub in subs:
        sub.undeclare()
    for s in sessions:
        s.close()
    print(json.dumps({"delays": delays, "via_shm": via_shm}), flush=True)


def run(frames: int = 300, rate_hz: float = 30.0, width: int = 640, height: int = 480) -> dict[str, Any]:
    """Publish ``frames`` rounds of the three ways at ``rate_hz``; return the figures by way."""
    from zenoh import shm

    shm_port, tcp_port = free_port(), free_port()
    pub_shm = _session(f"tcp/127.0.0.1:{shm_port}", None, True)
    pub_tcp = _session(f"tcp/127.0.0.1:{tcp_port}", None, False)
    seconds = frames * len(KINDS) / rate_hz + 6.0
    child = subprocess.Popen(
        [sys.executable, "-m", "teleop_rt.measure.video_transport", "--subscriber", str(shm_port), str(tcp_port), f"{seconds:.1f}"],
        stdout=subprocess.PIPE,
        text=True,
        cwd=os.getcwd(),
    )
    try:
        if child.stdout is None or child.stdout.readline().strip() != "ready":
            raise RuntimeError("the subscriber did not start")
        publishers = {
            "explicit_shm": pub_shm.declare_publisher(KEY, express=True),
            "implicit_shm": pub_shm.declare_publisher(KEY, express=True),
            "tcp": pub_tcp.declare_publisher(KEY, express=True),
        }
        template = RawImageTemplate("head_camera_optical", width, height)
        provider = shm.ShmProvider.default_backend(8 * template.size)
        image = np.random.default_rng(0).integers(0, 255, (height, width, 3), dtype=np.uint8)
        time.sleep(2.0)  # the sessions find each other
        put_ns: dict[str, list[int]] = {k: [] for k in KINDS}
        period = 1.0 / (rate_hz * len(KINDS))
        for n in range(frames):
            for i, kind in enumerate(KINDS):
                t0 = time.monotonic_ns()
                if kind == "explicit_shm":
                    buf = provider.alloc(template.size, policy=shm.BlockOn(shm.GarbageCollect()))
                    template.write_into(buf, n, image)
                    payload: Any = buf
                else:
                    payload = template.encode(n, image)
                publishers[kind].put(payload, attachment=Attachment(i, t0).encode())
                put_ns[kind].append(time.monotonic_ns() - t0)
                time.sleep(period)
        out, _ = child.communicate(timeout=seconds + 60)
        heard = json.loads(out.strip().splitlines()[-1])
    finally:
        if child.poll() is None:
            child.kill()
        pub_shm.close()
        pub_tcp.close()
    return {
        kind: {"put": _summary(put_ns[kind]), "put_to_decoded": _summary(heard["delays"][kind]), "via_shm": heard["via_shm"][kind]}
        for kind in KINDS
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m teleop_rt.measure.video_transport", description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=300, help="rounds of the three ways (default 300)")
    p.add_argument("--rate", type=float, default=30.0, help="rounds per second (default 30)")
    p.add_argument("--subscriber", nargs=3, default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.subscriber is not None:
        subscriber(int(args.subscriber[0]), int(args.subscriber[1]), float(args.subscriber[2]))
        return 0
    if not (1 <= args.frames <= 100_000 and 0 < args.rate <= 1000):
        p.error("--frames must be in [1, 100000] and --rate in (0, 1000]")
    load = os.getloadavg()
    figures = run(args.frames, args.rate)
    print(f"raw 640x480 frames over Zenoh, {args.frames} rounds at {args.rate:g} Hz, load average {load[0]:.2f} {load[1]:.2f}")
    for kind, fig in figures.items():
        print(f"  {kind:13s} put {fig['put']}; put -> decoded {fig['put_to_decoded']}; {fig['via_shm']} via shared memory")
    return 0


if __name__ == "__main__":
    sys.exit(main())
