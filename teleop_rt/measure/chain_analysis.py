"""The analysis of ``measure chain``: the per-tick log (the loop's tick observer), the hop joins, the report.

Pure but for :class:`TickLog`'s place as a tick observer: the tests feed
:func:`analyse` synthetic logs with known delays. The run is
:mod:`teleop_rt.measure.chain_stage`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from teleop_rt.measure.report import Figure, StageReport
from teleop_rt.observers import TickRecord

if TYPE_CHECKING:
    from teleop_rt.measure.chain_stage import ChainBenchConfig

log = logging.getLogger(__name__)

RATE_HZ = 120.0
ARRIVAL_EXTRA_BUDGET_US = 1000.0  # DESIGN.md: operator sample arrival -> command on the wire p99 < one tick + 1 ms
CAPTURE_BUDGET_MS = 12.0  # DESIGN.md: camera capture -> encoded frame on the socket, 640x480, p99 < 12 ms


# -- the operator's motion ------------------------------------------------------------------------


def head_step_yaw(t_s: float, step_deg: float, period_s: float) -> float:
    """The step operator's head yaw [rad] at ``t_s``: ``+step/2`` and ``-step/2`` alternating every ``period_s``."""
    half = math.radians(step_deg) / 2.0
    return half if int(t_s // period_s) % 2 == 0 else -half


# -- the probe: the loop's view, one row per tick that sent a command -----------------------------


class TickLog:
    """Per tick: start, the sample used, when the command was handed over, the command seq and the backend's ack.

    A tick observer (:mod:`teleop_rt.observers`) given to the runtime's loop:
    while ``recording``, every tick whose command went out adds one row, up
    to ``capacity``. ``active`` is the supervisor's mode of that tick.
    """

    def __init__(self, capacity: int) -> None:
        self.tick_ns = np.zeros(capacity, dtype=np.int64)
        self.seq = np.full(capacity, -1, dtype=np.int64)
        self.receive_ns = np.zeros(capacity, dtype=np.int64)
        self.active = np.zeros(capacity, dtype=bool)
        self.command_ns = np.zeros(capacity, dtype=np.int64)
        self.command_seq = np.full(capacity, -1, dtype=np.int64)
        self.ack_seq = np.full(capacity, -1, dtype=np.int64)
        self.ack_ns = np.zeros(capacity, dtype=np.int64)
        self.ack_sent_ns = np.zeros(capacity, dtype=np.int64)  # the driver's send stamp of that state (its clock)
        self.n = 0
        self.recording = False

    def on_tick(self, tick: TickRecord) -> None:
        i = self.n
        if not self.recording or tick.command_ns is None or i >= self.tick_ns.size:
            return
        update = tick.update
        self.tick_ns[i] = tick.tick_ns
        self.seq[i] = -1 if update.sample_seq is None else update.sample_seq
        self.receive_ns[i] = 0 if update.sample_ns is None else update.sample_ns
        self.active[i] = tick.active
        self.command_ns[i] = tick.command_ns
        ack = tick.ack
        if ack is not None:  # backends that acknowledge (Zenoh drivers)
            self.command_seq[i] = ack.sent_seq
            self.ack_seq[i] = ack.acked_seq
            self.ack_ns[i] = ack.acked_ns
            self.ack_sent_ns[i] = ack.acked_sent_ns
        self.n = i + 1

    def status_fields(self) -> dict[str, object]:
        return {}

    def trimmed(self, name: str) -> NDArray[Any]:
        """A copy of the column ``name`` (an attribute above), its first :attr:`n` rows."""
        column: NDArray[Any] = getattr(self, name)
        return column[: self.n].copy()


# -- the result -------------------------------------------------------------------------------------


@dataclass
class ChainResult:
    """The raw samples [ms] by figure, the clock estimate, the counts, the report."""

    report: StageReport
    samples: dict[str, NDArray[np.float64]] = field(default_factory=dict)  # [ms], current_head_screen_error [deg]
    offset_ms: float | None = None  # runtime - client clock, as the client estimated it
    offset_uncertainty_ms: float | None = None
    driver_offset_ms: float | None = None  # driver - runtime clock over Zenoh (backend "zenoh")
    driver_offset_uncertainty_ms: float | None = None
    counts: dict[str, object] = field(default_factory=dict)
    config: ChainBenchConfig | None = None


# -- analysis (pure: synthetic logs in the tests) -------------------------------------------------


def estimate_offset(pongs: list[Any]) -> tuple[float, float] | None:
    """(offset, uncertainty) [ns] of the runtime's clock minus the client's, from the ping / pong exchanges; None without any."""
    from drivers.clock_sync import ClockSyncEstimator

    if not pongs:
        return None
    est = ClockSyncEstimator()
    for p in pongs:
        try:
            est.add(p.t1, p.t2, p.t3, p.t4)
        except ValueError as exc:  # a clock step or a corrupt pong: leave it out, say so
            log.warning("ping/pong exchange left out: %s", exc)
    result = est.estimate()
    return float(result.offset_ns), float(result.uncertainty_ns)


def first_frame_at_or_after(frame_seq_in_receive_order: NDArray[np.int64], seqs: NDArray[np.int64]) -> NDArray[np.int64]:
    """Per sample ``seqs[i]``: the index (in receive order) of the first frame whose operator seq is >= it, -1 if none.

    A frame answers sample ``s`` when its correction used ``s`` or a newer
    sample; the running maximum of the frames' seqs is monotonic, so a
    binary search finds it.
    """
    if frame_seq_in_receive_order.size == 0:
        return np.full(seqs.shape, -1, dtype=np.int64)
    running = np.maximum.accumulate(frame_seq_in_receive_order)
    idx = np.searchsorted(running, seqs, side="left").astype(np.int64)
    idx[idx >= running.size] = -1
    return idx


def analyse(
    cfg: ChainBenchConfig,
    ticks: TickLog,
    sends: list[tuple[int, int]],
    frames: list[Any],
    pongs: list[Any],
    wire_offset_ns: int,
    counts: dict[str, object],
    driver_offset: tuple[float, float] | None = None,
    frame_hops: dict[str, NDArray[np.int64]] | None = None,
) -> ChainResult:
    """Join the client's and the runtime's stamps into per-hop samples and build the report.

    ``driver_offset``: (offset, uncertainty) [ns] of the driver's clock minus the runtime's (Zenoh
    clock exchange), to split ``command_to_state`` at the driver's send stamp; None: not split.
    ``frame_hops``: the video process's per-frame stamps (:class:`teleop_rt.video_link.FrameHopLog`
    columns), joined with the client's frames by ``frame_id`` and ``send_ns`` to split ``capture_to_socket``
    (:data:`FRAME_HOPS`); None: not split.
    """
    from video.packet import parse_header

    ms = lambda a: np.asarray(a, dtype=np.float64) / 1e6  # noqa: E731
    samples: dict[str, NDArray[np.float64]] = {}
    sent_by_seq = dict(sends)
    offset = estimate_offset(pongs)
    off_ns = 0.0 if offset is None else offset[0]

    # the loop's hops: the first tick that used each sample
    seq, active = ticks.trimmed("seq"), ticks.trimmed("active")
    first = np.zeros(seq.size, dtype=bool)
    if seq.size:
        first[0] = seq[0] >= 0
        first[1:] = (seq[1:] != seq[:-1]) & (seq[1:] >= 0)
    first &= active
    tick_ns, receive_ns, command_ns = (
        ticks.trimmed("tick_ns")[first],
        ticks.trimmed("receive_ns")[first],
        ticks.trimmed("command_ns")[first],
    )
    samples["link_to_tick"] = ms(tick_ns - receive_ns)
    samples["tick_to_command"] = ms(command_ns - tick_ns)
    samples["arrival_to_command"] = ms(command_ns - receive_ns)
    used_seq = seq[first]
    sent = np.array([sent_by_seq.get(int(s), -1) for s in used_seq], dtype=np.int64)
    known = sent >= 0
    if offset is not None and known.any():
        # runtime realtime of the receive minus the send in runtime time (client stamp + offset)
        samples["operator_to_link"] = ms((receive_ns[known] + wire_offset_ns) - (sent[known] + off_ns))

    # command -> state, for backends that acknowledge
    cmd_seq, ack_seq, ack_ns, all_cmd_ns = (
        ticks.trimmed("command_seq"),
        ticks.trimmed("ack_seq"),
        ticks.trimmed("ack_ns"),
        ticks.trimmed("command_ns"),
    )
    if cmd_seq.size and (cmd_seq >= 0).any():
        running_ack = np.maximum.accumulate(ack_seq)
        j = np.searchsorted(running_ack, cmd_seq, side="left")
        ok = (cmd_seq >= 0) & (j < running_ack.size)
        jj = j[ok]
        delays = ack_ns[jj] - all_cmd_ns[ok]
        keep = delays >= 0
        samples["command_to_state"] = ms(delays[keep])
        if driver_offset is not None:
            # the driver's send stamp of the acknowledging state, on the runtime's realtime clock
            sent_by_driver = ticks.trimmed("ack_sent_ns")[jj][keep] - driver_offset[0]
            samples["command_to_driver"] = ms(sent_by_driver - (all_cmd_ns[ok][keep] + wire_offset_ns))
            samples["driver_to_runtime"] = ms((ack_ns[jj][keep] + wire_offset_ns) - sent_by_driver)

    # the frames, in receive order
    parsed = []
    for f in frames:
        try:
            parsed.append((f.receive_ns, parse_header(f.header)))
        except Exception as exc:  # noqa: BLE001 - a corrupt frame is counted, not fatal to the report
            log.warning("frame header unreadable: %s", exc)
    counts["frames_unreadable"] = len(frames) - len(parsed)
    if parsed:
        rx = np.array([r for r, _ in parsed], dtype=np.int64)
        capture = np.array([h.capture_ns for _, h in parsed], dtype=np.int64)
        send = np.array([h.send_ns for _, h in parsed], dtype=np.int64)
        fseq = np.array([h.operator_seq for _, h in parsed], dtype=np.int64)
        angle = np.array([h.raw_angle_deg for _, h in parsed], dtype=np.float64)
        fid = np.array([h.frame_id for _, h in parsed], dtype=np.int64)
        samples["capture_to_socket"] = ms(send - capture)
        if frame_hops is not None:
            samples.update(split_frame_hops(fid, send, frame_hops))
            counts["frames_without_hops"] = int(send.size - samples["capture_to_socket_joined"].size)
        if offset is not None:
            samples["socket_to_client"] = ms(rx - (send - off_ns))
            samples["capture_to_client"] = ms(rx - (capture - off_ns))
        counts["frames_missed_by_client"] = int(max(0, (fid.max() - fid.min() + 1) - np.unique(fid).size))
        used = fseq >= 0
        age = [rx[i] - sent_by_seq[int(fseq[i])] for i in np.flatnonzero(used) if int(fseq[i]) in sent_by_seq]
        if age:
            samples["correction_sample_age"] = ms(age)
        # A client without a history of its head poses places the screen with its current head
        # (docs/video_stream.md, step 3): its error is the head motion between the sample the frame's
        # correction used and the newest one sent when the frame arrived (the trace's yaw steps).
        send_seq = np.array([q for q, _ in sends], dtype=np.int64)
        send_ns = np.array([t for _, t in sends], dtype=np.int64)
        if send_seq.size and used.any():
            newest = send_seq[np.clip(np.searchsorted(send_ns, rx[used], side="right") - 1, 0, None)]
            yaw = lambda q: np.array([head_step_yaw(k / cfg.operator_rate_hz, cfg.step_deg, cfg.step_period_s) for k in q])  # noqa: E731
            samples["current_head_screen_error"] = np.degrees(np.abs(yaw(newest) - yaw(fseq[used])))
        # motion-to-photon of the correction: every sample the frames' range covers
        seqs = np.array(sorted(s for s, _ in sends if fseq[used].size and fseq[used].min() <= s <= fseq.max()), dtype=np.int64)
        idx = first_frame_at_or_after(fseq, seqs)
        ok = idx >= 0
        samples["motion_to_photon"] = ms(rx[idx[ok]] - np.array([sent_by_seq[int(s)] for s in seqs[ok]], dtype=np.int64))
        # steps: the first sample of each new head yaw
        view, corr = _step_answers(cfg, sends, rx, fseq, angle)
        if view.size:
            samples["view_motion_to_photon"] = ms(view)
            samples["step_motion_to_photon"] = ms(corr)
    report = _build_report(cfg, samples, offset, counts, driver_offset)
    return ChainResult(
        report=report,
        samples=samples,
        offset_ms=None if offset is None else offset[0] / 1e6,
        offset_uncertainty_ms=None if offset is None else offset[1] / 1e6,
        driver_offset_ms=None if driver_offset is None else driver_offset[0] / 1e6,
        driver_offset_uncertainty_ms=None if driver_offset is None else driver_offset[1] / 1e6,
        counts=counts,
        config=cfg,
    )


def _step_answers(
    cfg: ChainBenchConfig, sends: list[tuple[int, int]], rx: NDArray[np.int64], fseq: NDArray[np.int64], angle: NDArray[np.float64]
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Per head step: (client send -> first frame settled within ``settle_deg``, client send -> first frame whose correction knows it) [ns]."""
    period = 1.0 / cfg.operator_rate_hz
    seq_to_sent = dict(sends)
    step_seqs = [s for s, _ in sends if s > 0 and int((s * period) // cfg.step_period_s) != int(((s - 1) * period) // cfg.step_period_s)]
    view: list[int] = []
    corr: list[int] = []
    for k, s in enumerate(step_seqs):
        nxt = step_seqs[k + 1] if k + 1 < len(step_seqs) else None
        knows = np.flatnonzero((fseq >= s) & ((fseq < nxt) if nxt is not None else True))
        if knows.size == 0:
            continue
        settled = knows[angle[knows] <= cfg.settle_deg]
        if settled.size == 0:
            continue  # the run ended (or the next step came) before the robot caught up
        view.append(int(rx[settled[0]] - seq_to_sent[s]))
        corr.append(int(rx[knows[0]] - seq_to_sent[s]))
    return np.asarray(view, dtype=np.int64), np.asarray(corr, dtype=np.int64)


#: capture_to_socket's hops, each from -> to of the frame log's stamps (a frame whose stamps lack one is left out of it)
FRAME_HOPS: dict[str, tuple[str, str]] = {
    "capture_to_rendered": ("capture_ns", "rendered_ns"),  # the stand-in's software render (capture: the state's sim time)
    "rendered_to_camera_put": ("rendered_ns", "camera_sent_ns"),  # its CDR (or JPEG) and the puts before the image's
    "camera_put_to_arrival": ("camera_sent_ns", "arrival_ns"),  # Zenoh to the video process (shared memory here)
    "arrival_to_encoded": ("arrival_ns", "encoded_ns"),  # the stream thread wakes, looks up, compensates, JPEG
    "encoded_to_put": ("encoded_ns", "put_ns"),  # the packet, its put on the frame key
    "put_to_handover": ("put_ns", "handover_ns"),  # Zenoh to the runtime, its checks, the hand-over to the link
    "rendered_to_socket": ("rendered_ns", "handover_ns"),  # all of it but the render: the part this code owns
}


def split_frame_hops(
    frame_id: NDArray[np.int64], send_ns: NDArray[np.int64], log: dict[str, NDArray[np.int64]]
) -> dict[str, NDArray[np.float64]]:
    """Per hop of :data:`FRAME_HOPS`: its durations [ms] over the client's frames (``frame_id``, their ``send_ns``) found in ``log``."""
    rows = {int(f): i for i, f in enumerate(log["frame_id"])}
    idx = [rows.get(int(f), -1) for f in frame_id]
    keep = np.array([i >= 0 and int(log["handover_ns"][i]) == int(s) for i, s in zip(idx, send_ns)], dtype=bool)
    sel = np.asarray(idx, dtype=np.int64)[keep] if keep.size else np.zeros(0, dtype=np.int64)
    # the frames joined, their whole capture -> socket (what the hops add up to)
    out: dict[str, NDArray[np.float64]] = {"capture_to_socket_joined": (log["handover_ns"][sel] - log["capture_ns"][sel]) / 1e6}
    for name, (a, b) in FRAME_HOPS.items():
        t0, t1 = log[a][sel], log[b][sel]
        ok = (t0 != 0) & (t1 != 0)
        out[name] = (t1[ok] - t0[ok]).astype(np.float64) / 1e6
    return out


FIGURE_ORDER = (
    "operator_to_link",
    "link_to_tick",
    "tick_to_command",
    "arrival_to_command",
    "command_to_state",
    "command_to_driver",
    "driver_to_runtime",
    "capture_to_socket",
    *FRAME_HOPS,
    "socket_to_client",
    "capture_to_client",
    "correction_sample_age",
    "motion_to_photon",
    "step_motion_to_photon",
    "current_head_screen_error",
)
UNITS = {"current_head_screen_error": "deg"}


def _build_report(
    cfg: ChainBenchConfig,
    samples: dict[str, NDArray[np.float64]],
    offset: tuple[float, float] | None,
    counts: dict[str, object],
    driver_offset: tuple[float, float] | None = None,
) -> StageReport:
    report = StageReport(stage="chain")
    for name in FIGURE_ORDER:
        if name in samples and samples[name].size:
            report.figures[name] = Figure.of(samples[name], UNITS.get(name, "ms"))
    if "view_motion_to_photon" in samples and samples["view_motion_to_photon"].size:
        report.baselines["view_motion_to_photon"] = Figure.of(samples["view_motion_to_photon"], "ms")
        report.add_ratio("step_motion_to_photon", "view_motion_to_photon")
    if "arrival_to_command" in report.figures:
        report.add_budget("arrival_to_command", "p99", (1e6 / RATE_HZ + ARRIVAL_EXTRA_BUDGET_US) / 1e3)
    if "capture_to_socket" in report.figures:
        report.add_budget("capture_to_socket", "p99", CAPTURE_BUDGET_MS)
    render = report.figures.get("capture_to_rendered")
    rest = report.figures.get("rendered_to_socket")
    if render is not None and rest is not None:
        verdict = (
            "the render alone misses the budget, so no code after it can make capture_to_socket hold on this machine"
            if render.p99 >= CAPTURE_BUDGET_MS
            else f"{CAPTURE_BUDGET_MS - render.p99:.1f} ms of the budget are left after the render's p99"
        )
        report.notes.append(
            f"capture_to_socket = capture_to_rendered (the stand-in's software render, from the stamp of the physics state"
            f" it shows: median {render.median:.2f} / p99 {render.p99:.2f} ms) + rendered_to_socket (everything after it,"
            f" this code: median {rest.median:.2f} / p99 {rest.p99:.2f} ms); {verdict}. The hops join each frame the client"
            " received with the video process's stamps of it; they cross the processes' realtime clocks (each process"
            " samples its realtime - monotonic offset when it starts)"
        )
    if cfg.deployment is not None:
        where = f"drivers {', '.join(cfg.drivers)} of {cfg.deployment.path}, over Zenoh"
    elif cfg.connect is not None:
        where = f"drivers {', '.join(cfg.drivers)} already running at {', '.join(cfg.connect)}, over Zenoh"
    elif cfg.backend == "sim":
        where = "the stand-in in this process (renders here)"
    elif cfg.backend == "standin" and cfg.video_process is not False:
        where = (
            "the runtime's layout (teleop-rt demo, serve --backend standin): the stand-in as a child process over Zenoh"
            f" (renders there), the video pipeline in its own process ({cfg.video_input} frames from the stand-in)"
        )
    else:
        where = "the stand-in as its own process over Zenoh (renders there), the video pipeline in the runtime's process"
    report.notes.append(
        f"robot: {where}; operator v1 at {cfg.operator_rate_hz:g} Hz, head yaw steps of {cfg.step_deg:g} deg every {cfg.step_period_s:g} s"
    )
    if offset is None:
        report.notes.append("clock offset: no pong came back, cross-clock figures left out")
    else:
        report.notes.append(
            f"clock offset runtime - client (ping/pong, minimum-delay filter): {offset[0] / 1e6:+.3f} ms +/- {offset[1] / 1e6:.3f} ms; "
            "operator_to_link, socket_to_client and capture_to_client carry that uncertainty (one machine here: the true offset is 0)"
        )
    if "driver_clock_error" in counts:
        report.notes.append(
            f"driver clock offset unavailable ({counts['driver_clock_error']}): command_to_state is not split at the driver"
        )
    if driver_offset is not None:
        report.notes.append(
            f"clock offset driver - runtime (Zenoh clock exchange): {driver_offset[0] / 1e6:+.3f} ms +/- {driver_offset[1] / 1e6:.3f} ms; "
            "command_to_driver (command handed over -> the driver sends the state acknowledging it) and driver_to_runtime carry it"
        )
    if cfg.netem is not None:
        up, down = cfg.netem
        report.notes.append(f"operator link through teleop-rt netem: upstream {up.describe()}, downstream {down.describe()}")
    if cfg.zenoh_netem is not None:
        up, down = cfg.zenoh_netem
        report.notes.append(f"Zenoh link through teleop-rt netem: runtime->driver {up.describe()}, driver->runtime {down.describe()}")
    report.notes.append(
        "what the operator experiences: "
        + ", ".join(
            f"{k} {v}"
            for k, v in counts.items()
            if k in ("stale_input_holds", "frames_dropped_by_stream", "frames_missed_by_client", "frames_received")
        )
    )
    report.notes.append(
        "baseline: a head-locked screen answers a head step only when the robot camera has turned (view_motion_to_photon); "
        "step_motion_to_photon is when the compensated screen answers the same steps"
    )
    return report
