"""Metrics over sorting episodes, the readable summary, and the Markdown report with first/last frames.

Definitions (per episode, summed over episodes):

- attempts: pick attempts (set-asides of unsure parts included); placed: parts released over a bin;
  pick success rate = (placed + set aside) / attempts.
- With simulation truth: correct-bin rate = parts in the bin of their class / parts in any bin;
  sorted rate = parts in the bin of their class / all parts; mis-sorts = parts in another class's bin;
  left = parts still on the table; lost = parts on the floor.
- picks per minute = placed parts per minute of the backend's clock (simulated time);
  real-time factor = backend time / wall time of the whole loop (rendering and detection included).
- Failure causes: each failed attempt by outcome and stage, parts left by reason.
- Timeline: cell time per phase (perception wait, approach, grasp, carry, place, observe, recovery) and
  each phase's share; a clean pick is one placed at the first try of its part without a re-route (the
  median of their cell times is the cycle time of the motions themselves).
- Perception: the time allowed per frame on a clock that stands while the host computes, beside the
  wall time the detections took here (median, maximum).
- Per class (with truth): each true class's parts, sorted rate and where the others ended.
"""

from __future__ import annotations

import re
import statistics
from collections import Counter
from pathlib import Path

from twin.camera import Frame
from twin.cell.perception import PartView
from twin.cell.records import MISSED, PHASES, PLACED, SET_ASIDE, EpisodeObserver, EpisodeRecord
from twin.cell.truth import DetectionCounts, EpisodeTruth


class FrameKeeper(EpisodeObserver):
    """Keeps the first and the last frame of an episode with their detections (for the report)."""

    def __init__(self) -> None:
        self.first: tuple[Frame, list[PartView]] | None = None
        self.last: tuple[Frame, list[PartView]] | None = None
        self.record: EpisodeRecord | None = None

    def on_frame(self, index: int, frame: Frame, views: list[PartView]) -> None:
        if self.first is None:
            self.first = (frame, views)
        self.last = (frame, views)

    def on_end(self, record: EpisodeRecord) -> None:
        self.record = record


class ProgressPrinter(EpisodeObserver):
    """One line per pick attempt on a text stream (stderr by default)."""

    def __init__(self, stream=None):
        import sys

        self.stream = stream or sys.stderr

    def on_pick(self, record) -> None:
        stage = f" at {record.stage}" if record.stage else ""
        print(
            f"  pick {record.index + 1:3d}: {record.cls:<16s} score {record.score:.2f}  {record.outcome}{stage}"
            f"  ({record.sim_time:.1f} s sim, {record.wall_time:.2f} s wall)",
            file=self.stream,
            flush=True,
        )

    def on_end(self, record) -> None:
        print(f"  episode ended: {record.stop_reason}", file=self.stream, flush=True)


def summarise(records: list[EpisodeRecord], truths: list[EpisodeTruth] | None = None) -> dict:
    """Metrics over episodes (see the module docstring); truth figures only when ``truths`` is given."""
    picks = [p for r in records for p in r.picks]
    placed = sum(p.outcome == PLACED for p in picks)
    set_aside = sum(p.outcome == SET_ASIDE for p in picks)
    sim_time = sum(r.sim_time for r in records)
    wall_time = sum(r.wall_time for r in records)
    failures = Counter(f"{p.outcome} at {p.stage}" for p in picks if p.outcome not in (PLACED, SET_ASIDE))
    left = Counter(_reason(item["why"]) for r in records for item in r.left)
    out = {
        "episodes": len(records),
        "attempts": len(picks),
        "placed": placed,
        "set_aside": set_aside,
        "pick_success_rate": round((placed + set_aside) / max(len(picks), 1), 4),
        "missed": sum(p.outcome == MISSED for p in picks),
        "dropped": sum(p.outcome == "dropped" for p in picks),
        "picks_per_minute_sim": round(placed / max(sim_time, 1e-9) * 60, 2),
        "cycle_time_sim_s": round(sim_time / max(placed, 1), 3),
        "cycle_time_wall_s": round(wall_time / max(placed, 1), 3),
        "sim_time_s": round(sim_time, 2),
        "wall_time_s": round(wall_time, 2),
        "real_time_factor": round(sim_time / max(wall_time, 1e-9), 2),
        "failures": dict(failures.most_common()),
        "left_on_table_by_reason": dict(left.most_common()),
        "stop_reasons": dict(Counter(_reason(r.stop_reason) for r in records).most_common()),
        "errors": [r.error for r in records if r.error],
        "gripper_checks": sum(r.gripper_checks for r in records),
        "caught_on_gripper": sum(r.caught for r in records),
        "pushed_over": sum(r.toppled for r in records),
        "nudged": sum(r.nudged for r in records),
        "timeline": _timeline(records),
    }
    if truths:
        parts = sum(len(t.classes) for t in truths)
        correct = sum(t.correct for t in truths)
        in_bins = sum(t.in_bins for t in truths)
        det = {k: DetectionCounts() for k in ("all", "confident")}
        for t in truths:
            for k, counts in t.detection.items():
                det[k].add(counts)
        mis = Counter(
            f"{c} -> {f}"
            for t in truths
            for c, f in zip(t.classes, t.final, strict=True)
            if f not in (c, "table", "floor")
        )
        out["truth"] = {
            "parts": parts,
            "correct_bin": correct,
            "in_bins": in_bins,
            "correct_bin_rate": round(correct / max(in_bins, 1), 4),
            "sorted_rate": round(correct / max(parts, 1), 4),
            "mis_sorted": in_bins - correct,
            "mis_sorts": dict(mis.most_common()),
            "left_on_table": sum(t.final.count("table") for t in truths),
            "lost_on_floor": sum(t.final.count("floor") for t in truths),
            "detection": {k: v.to_dict() for k, v in det.items()},
            "per_class": _per_class(truths),
        }
    return out


def _timeline(records: list[EpisodeRecord]) -> dict:
    """Cell time per phase and its share, the clean picks' cycle time, and perception time."""
    totals = {k: sum(r.phases.get(k, 0.0) for r in records) for k in PHASES}
    total = sum(totals.values())
    clean = [
        p.sim_time
        for r in records
        for i, p in enumerate(r.picks)
        if p.outcome == PLACED and p.held_class is None and not _tried_before(r, i)
    ]
    walls = [w for r in records for w in r.perception_wall]
    allowed = sorted({r.perception_time for r in records})
    return {
        "phases_s": {k: round(v, 2) for k, v in totals.items() if v > 0},
        "phase_share": {k: round(v / total, 4) for k, v in totals.items() if v > 0} if total > 0 else {},
        "clean_picks": len(clean),
        "clean_pick_cycle_median_s": round(statistics.median(clean), 3) if clean else None,
        "perception_allowed_s": allowed[0] if len(allowed) == 1 else allowed,
        "perception_wall_median_s": round(statistics.median(walls), 4) if walls else None,
        "perception_wall_max_s": round(max(walls), 4) if walls else None,
    }


def _tried_before(record: EpisodeRecord, i: int) -> bool:
    """Whether an attempt before ``record.picks[i]`` failed or set aside a part at the same spot (3 cm)."""
    here = record.picks[i].position
    return any(
        p.outcome != PLACED and float(((p.position - here)[:2] ** 2).sum()) ** 0.5 < 0.03 for p in record.picks[:i]
    )


def _per_class(truths: list[EpisodeTruth]) -> dict:
    """Per true class: parts, how many ended in their bin, the sorted rate, and where the others ended."""
    out = {}
    for cls in sorted({c for t in truths for c in t.classes}):
        ends = Counter(f for t in truths for c, f in zip(t.classes, t.final, strict=True) if c == cls)
        parts = sum(ends.values())
        out[cls] = {
            "parts": parts,
            "sorted": ends[cls],
            "sorted_rate": round(ends[cls] / max(parts, 1), 4),
            "elsewhere": {k: v for k, v in ends.most_common() if k != cls},
        }
    return out


def _reason(text: str) -> str:
    """A reason without its details and numbers (so equal causes count together)."""
    head = re.sub(r" \(.*?\)", "", text.split(":")[0])
    return re.sub(r"\d+(\.\d+)?\s*", "", head).strip() or text


def format_summary(summary: dict) -> str:
    """The readable summary printed by ``twin run`` / ``twin demo``."""
    s = summary
    lines = [
        f"Sorting: {s['placed']} parts placed in {s['attempts']} attempts"
        f" (success {s['pick_success_rate'] * 100:.1f} %, {s['set_aside']} set aside to look again)",
        f"  {s['picks_per_minute_sim']:.1f} picks per minute of cell time; {s['cycle_time_sim_s']:.1f} s per part "
        f"({s['cycle_time_wall_s']:.2f} s wall), real-time factor {s['real_time_factor']:.1f}",
    ]
    tl = s.get("timeline", {})
    if tl.get("phase_share"):
        lines.append(
            "  cell time: "
            + ", ".join(f"{k} {v * 100:.0f} %" for k, v in tl["phase_share"].items())
            + (f"; clean pick {tl['clean_pick_cycle_median_s']:.2f} s (median)" if tl["clean_picks"] else "")
        )
    if s["failures"]:
        lines.append("  failed attempts: " + ", ".join(f"{k} x{v}" for k, v in s["failures"].items()))
    if s.get("caught_on_gripper"):
        lines.append(f"  parts found caught on the gripper: {s['caught_on_gripper']} (of {s['gripper_checks']} checks)")
    if s.get("pushed_over"):
        lines.append(f"  standing parts pushed over: {s['pushed_over']}")
    if s.get("nudged"):
        lines.append(f"  hemmed-in parts slid free: {s['nudged']}")
    if s["left_on_table_by_reason"]:
        lines.append("  left on the table: " + ", ".join(f"{k} x{v}" for k, v in s["left_on_table_by_reason"].items()))
    lines.append("  stopped: " + ", ".join(f"{k} x{v}" if v > 1 else k for k, v in s["stop_reasons"].items()))
    if "truth" in s:
        t = s["truth"]
        d = t["detection"]["all"]
        lines += [
            f"Ground truth: {t['correct_bin']} of {t['parts']} parts in the right bin"
            f" (sorted {t['sorted_rate'] * 100:.1f} %,"
            f" correct-bin rate {t['correct_bin_rate'] * 100:.1f} %), {t['mis_sorted']} mis-sorted,"
            f" {t['left_on_table']} left, {t['lost_on_floor']} on the floor",
            f"  live detection: precision {d['precision']:.3f}, recall {d['recall']:.3f} "
            f"(at the pick threshold: {t['detection']['confident']['precision']:.3f} / "
            f"{t['detection']['confident']['recall']:.3f})",
        ]
    for e in s["errors"]:
        lines.append(f"  error: {e}")
    return "\n".join(lines)


def write_report(out: Path, summary: dict, keeper: FrameKeeper, *, title: str = "twin sorting episode") -> list[Path]:
    """Write ``out/report.md`` with ``first.png`` and ``last.png`` (frames with their detections).

    Returns:
        The files written (each written atomically).
    """
    from twin.detect.infer import draw_detections
    from twin.fileio import write_bytes_atomic, write_png_atomic

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    images = {}
    for name, item in (("first", keeper.first), ("last", keeper.last)):
        if item is None:
            continue
        frame, views = item
        path = out / f"{name}.png"
        write_png_atomic(path, draw_detections(frame.rgb, [v.detection for v in views]))
        files.append(path)
        images[name] = path.name
    text = [f"# {title}", "", "```", format_summary(summary), "```", ""]
    if images:
        text += ["| first frame | last frame |", "|---|---|"]
        text += [" | ".join(f"![{k}]({v})" for k, v in images.items()).join(["| ", " |"]), ""]
    record = keeper.record
    if record is not None and record.picks:
        phases = [k for k in PHASES if any(k in p.phases for p in record.picks)]
        text += [
            "## Picks",
            "",
            "Cell time per phase [s] from the end of the attempt before (the wait for the frame's detections,"
            " then the motions).",
            "",
            "| # | class | score | outcome | grasp width mm | cell time s | " + " | ".join(phases) + " |",
            "|---|---|---|---|---|---|" + "---|" * len(phases),
        ]
        for p in record.picks:
            stage = f" ({p.stage})" if p.stage else ""
            if p.note and p.note != "target left the table":
                stage += f": {p.note}"
            times = " | ".join(f"{p.phases[k]:.2f}" if k in p.phases else "" for k in phases)
            text.append(
                f"| {p.index + 1} | {p.cls} | {p.score:.2f} | {p.outcome}{stage} | {p.grasp.width * 1000:.0f} |"
                f" {p.sim_time:.1f} | {times} |"
            )
        text.append("")
    path = out / "report.md"
    write_bytes_atomic(path, "\n".join(text).encode())
    files.append(path)
    return files
