"""The report of a recorded session (``oasis-robot run --record DIR`` at its end, ``oasis-robot report DIR`` later).

Read from the dataset alone, so a session reported today and one reported next month from the same directory
agree: success per instruction with Wilson intervals, chunk latency and staleness, control-tick jitter, holds by
reason, each episode's executed path against the plans it was sent, and what produced it all (the checkpoint's
sha256, the server, the robot config). Written as ``report.json`` (the figures) and ``report.html`` (one
self-contained file: tables and inline SVG plots, nothing fetched).
"""

from __future__ import annotations

import html
import json
import math
from collections import Counter
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from oasis_client.lerobot_writer import DATA_PATH, EPISODES_PATH, INFO_PATH, STATE_KEY, TASKS_PATH, import_pyarrow
from oasis_client.report import hold_kind

Z_95 = 1.959964  # the normal quantile of a two-sided 95% interval
REPORT_JSON, REPORT_HTML = "report.json", "report.html"
COLUMNS = (
    "episode_index",
    "task_index",
    STATE_KEY,
    "rollout.commanded",
    "rollout.hold_reason",
    "rollout.chunk_seq",
    "rollout.latency_ms",
    "rollout.chunk_age_ms",
    "rollout.chunk_targets",
    "rollout.time_s",
)


def wilson_interval(successes: int, trials: int, z: float = Z_95) -> tuple[float, float]:
    """The Wilson score interval of a success rate (sound at 0 or n successes of a few trials, unlike p +- z*se)."""
    if trials == 0:
        return (0.0, 1.0)
    p = successes / trials
    denominator = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denominator
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denominator
    return (max(0.0, centre - half), min(1.0, centre + half))


def percentiles(values: np.ndarray) -> dict[str, float | int]:
    """count, p50, p90, p99 and max of the finite values (NaN figures when there are none)."""
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return {"count": 0, "p50": math.nan, "p90": math.nan, "p99": math.nan, "max": math.nan}
    p50, p90, p99 = np.percentile(finite, [50, 90, 99])
    return {
        "count": int(finite.size),
        "p50": float(p50),
        "p90": float(p90),
        "p99": float(p99),
        "max": float(finite.max()),
    }


@dataclass
class EpisodeRecord:
    """One recorded episode, as the report reads it."""

    index: int
    instruction: str  # the last it ran under: the one its label judges
    success: bool | None
    stopped: str
    ticks: int
    positions: np.ndarray  # (T, 3) measured end-effector positions, base frame
    plans: list[np.ndarray] = field(default_factory=list)  # (H, 3) target positions of each chunk it executed


@dataclass
class SessionReport:
    """A session's figures (report.json) and what the HTML shows."""

    dataset: str
    recording: dict[str, Any]
    episodes: int
    frames: int
    fps: float
    success: list[dict[str, Any]]  # per instruction, then "all"
    unlabelled: int  # episodes nobody judged
    latency_ms: dict[str, float | int]  # per chunk: frame capture -> arrival
    chunk_age_ms: dict[str, float | int]  # per commanded tick: frame capture -> the tick that used the chunk
    tick_jitter_ms: dict[str, float | int]  # |tick interval - 1 / fps|
    holds: dict[str, dict[str, int]]  # reason kind -> {"holds": times the arm stopped for it, "ticks": ticks held}
    per_episode: list[dict[str, Any]]
    # What the plots draw, not in report.json:
    records: list[EpisodeRecord] = field(default_factory=list, repr=False)
    latencies: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    ages: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)

    def figures(self) -> dict[str, Any]:
        """report.json's content: every field but the plots' data."""
        plotted = ("records", "latencies", "ages")
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name not in plotted}

    def text(self) -> str:
        """The report as the terminal shows it."""
        model = self.recording.get("model") or {}
        lines = [
            f"session report: {self.dataset}: {self.episodes} episodes, {self.frames} ticks at {self.fps:g} Hz",
            f"  model {model.get('name')} sha256 {model.get('sha256')} via {self.recording.get('server')}",
            "  success by instruction (95% Wilson interval):",
        ]
        for row in self.success:
            low, high = row["interval"]
            rate = f"{row['successes']}/{row['episodes']} ({_pct(row['rate'])}, {_pct(low)}-{_pct(high)})"
            lines.append(f"    {rate}  {row['instruction']}")
        if self.unlabelled:
            lines.append(f"    {self.unlabelled} episodes unlabelled (left out of the rates)")
        for name, figures in (
            ("chunk latency", self.latency_ms),
            ("chunk age at use", self.chunk_age_ms),
            ("tick jitter", self.tick_jitter_ms),
        ):
            lines.append(
                f"  {name} ms: p50 {figures['p50']:.1f} p90 {figures['p90']:.1f} p99 {figures['p99']:.1f} "
                f"max {figures['max']:.1f} (n={figures['count']})"
            )
        lines.append("  holds (times the arm stopped, ticks held):" + ("" if self.holds else " none"))
        lines += [f"    {h['holds']}x, {h['ticks']} ticks  {kind}" for kind, h in self.holds.items()]
        return "\n".join(lines)


def read_session(root: str | Path) -> SessionReport:
    """The report of the recorded session in ``root`` (a dataset ``oasis-robot run --record`` wrote)."""
    pa, pq = import_pyarrow()
    root = Path(root)
    info_path = root / INFO_PATH
    if not info_path.exists():
        raise FileNotFoundError(f"{root}: no {INFO_PATH}: not a recorded session (oasis-robot run --record DIR)")
    info = json.loads(info_path.read_text())
    missing = [c for c in COLUMNS if c not in info.get("features", {})]
    if missing:
        raise ValueError(f"{root}: no {missing[0]!r} feature: a demonstration dataset, not a recorded rollout")
    tasks = pq.read_table(root / TASKS_PATH).to_pydict()
    task_text = dict(zip(tasks["task_index"], tasks.get("task") or tasks["__index_level_0__"]))
    episodes = pq.read_table(root / EPISODES_PATH.format(chunk_index=0, file_index=0)).to_pylist()
    episodes.sort(key=lambda e: e["episode_index"])
    files = sorted({(e["data/chunk_index"], e["data/file_index"]) for e in episodes})
    table = pa.concat_tables(
        [pq.read_table(root / DATA_PATH.format(chunk_index=c, file_index=f), columns=list(COLUMNS)) for c, f in files]
    )
    data = {name: table.column(name).to_numpy(zero_copy_only=False) for name in COLUMNS}
    fps = float(info["fps"])

    records: list[EpisodeRecord] = []
    latencies, ages, jitter = [], [], []
    holds: dict[str, Counter[str]] = {"holds": Counter(), "ticks": Counter()}
    for ep in episodes:
        rows = np.flatnonzero(data["episode_index"] == ep["episode_index"])
        commanded = data["rollout.commanded"][rows].astype(bool)
        reasons = data["rollout.hold_reason"][rows]
        seqs = data["rollout.chunk_seq"][rows]
        record = EpisodeRecord(
            index=int(ep["episode_index"]),
            instruction=task_text[int(data["task_index"][rows[-1]])],
            success=ep.get("success"),
            stopped=str(ep.get("stopped", "")),
            ticks=len(rows),
            positions=np.stack(data[STATE_KEY][rows])[:, :3],
        )
        moved = False
        for i in range(len(rows)):
            if commanded[i]:
                moved = True
                continue
            kind = hold_kind(str(reasons[i]))
            holds["ticks"][kind] += 1
            if moved and commanded[i - 1]:
                holds["holds"][kind] += 1  # the arm stopped for it (the wait before the first command is no stop)
        first_rows = [row for i, row in enumerate(rows) if seqs[i] >= 0 and (i == 0 or seqs[i - 1] != seqs[i])]
        for row in first_rows:  # each chunk once, at the first tick that used it
            latencies.append(float(data["rollout.latency_ms"][row]))
            record.plans.append(np.stack(data["rollout.chunk_targets"][row])[:, :3])
        ages += [float(a) for a in data["rollout.chunk_age_ms"][rows][commanded]]
        times = data["rollout.time_s"][rows].astype(np.float64)
        jitter += list(np.abs(np.diff(times) - 1.0 / fps) * 1e3)
        records.append(record)

    success_rows = []
    labelled = [r for r in records if r.success is not None]
    by_instruction: dict[str, list[bool]] = {}
    for r in labelled:
        by_instruction.setdefault(r.instruction, []).append(bool(r.success))
    for instruction, results in [*by_instruction.items(), ("all", [bool(r.success) for r in labelled])]:
        wins = sum(results)
        success_rows.append(
            {
                "instruction": instruction,
                "episodes": len(results),
                "successes": wins,
                "rate": wins / len(results) if results else math.nan,
                "interval": list(wilson_interval(wins, len(results))),
            }
        )
    kinds = sorted(set(holds["ticks"]) | set(holds["holds"]), key=lambda k: -holds["ticks"][k])
    return SessionReport(
        dataset=str(root),
        recording=info.get("oasis", {}).get("recording", {}),
        episodes=len(records),
        frames=int(table.num_rows),
        fps=fps,
        success=success_rows,
        unlabelled=len(records) - len(labelled),
        latency_ms=percentiles(np.asarray(latencies)),
        chunk_age_ms=percentiles(np.asarray(ages)),
        tick_jitter_ms=percentiles(np.asarray(jitter)),
        holds={k: {"holds": holds["holds"][k], "ticks": holds["ticks"][k]} for k in kinds},
        per_episode=[
            {
                "episode": r.index,
                "instruction": r.instruction,
                "success": r.success,
                "stopped": r.stopped,
                "ticks": r.ticks,
                "chunks": len(r.plans),
            }
            for r in records
        ],
        records=records,
        latencies=np.asarray(latencies),
        ages=np.asarray(ages),
    )


def print_report(root: str | Path) -> None:
    """The session report of a recording: printed, and written beside it as report.json and report.html."""
    report = read_session(root)
    _, page = write_report(report, root)
    print(report.text(), flush=True)
    print(f"report: {page}", flush=True)


def write_report(report: SessionReport, root: str | Path) -> tuple[Path, Path]:
    """report.json and report.html in ``root``; their paths."""
    root = Path(root)
    json_path, html_path = root / REPORT_JSON, root / REPORT_HTML
    json_path.write_text(json.dumps(_finite(report.figures()), indent=2) + "\n")
    html_path.write_text(render_html(report))
    return json_path, html_path


def _finite(value: Any) -> Any:
    """NaN -> None, so report.json is strict JSON."""
    if isinstance(value, float):
        return None if math.isnan(value) else value
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


# --- HTML -----------------------------------------------------------------------------------------------------


def render_html(report: SessionReport) -> str:
    """One self-contained page: the figures' tables, two histograms and a path plot per episode."""
    e = html.escape
    model = report.recording.get("model") or {}
    rows = "".join(
        f"<tr><td>{e(r['instruction'])}</td><td>{r['successes']}/{r['episodes']}</td>"
        f"<td>{_pct(r['rate'])}</td><td>{_pct(r['interval'][0])}&ndash;{_pct(r['interval'][1])}</td></tr>"
        for r in report.success
    )
    holds = "".join(
        f"<tr><td>{e(kind)}</td><td>{h['holds']}</td><td>{h['ticks']}</td></tr>" for kind, h in report.holds.items()
    )
    timing = "".join(
        f"<tr><td>{name}</td>{''.join(f'<td>{_ms(f[k])}</td>' for k in ('p50', 'p90', 'p99', 'max'))}"
        f"<td>{f['count']}</td></tr>"
        for name, f in (
            ("chunk latency (capture &rarr; arrival)", report.latency_ms),
            ("chunk age at use (capture &rarr; tick)", report.chunk_age_ms),
            ("control-tick jitter", report.tick_jitter_ms),
        )
    )
    paths = "".join(
        f"<figure>{_path_svg(r)}<figcaption>episode {r.index}: {e(r.instruction)} &mdash; "
        f"{'success' if r.success else 'failure' if r.success is not None else 'unlabelled'} "
        f"({e(r.stopped)}, {r.ticks} ticks)</figcaption></figure>"
        for r in report.records
    )
    config = e(json.dumps(report.recording, indent=2, default=str))
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>OASIS session report</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 2em; color: #222; }}
table {{ border-collapse: collapse; margin: 0.5em 0 1.5em; }}
td, th {{ border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; }}
figure {{ display: inline-block; margin: 0.5em; }}
figcaption {{ font-size: 0.85em; max-width: 320px; }}
pre {{ background: #f5f5f5; padding: 1em; overflow-x: auto; }}
</style></head><body>
<h1>OASIS session report</h1>
<p>{e(report.dataset)}: {report.episodes} episodes, {report.frames} ticks at {report.fps:g} Hz.
Model <b>{e(str(model.get("name")))}</b>, sha256 <code>{e(str(model.get("sha256")))}</code>,
server {e(str(report.recording.get("server")))}, client {e(str(report.recording.get("client")))}.</p>
<h2>Success</h2>
<table><tr><th>instruction</th><th>successes</th><th>rate</th><th>95% Wilson interval</th></tr>{rows}</table>
<p>{report.unlabelled} episodes unlabelled (left out of the rates).</p>
<h2>Timing (ms)</h2>
<table><tr><th></th><th>p50</th><th>p90</th><th>p99</th><th>max</th><th>n</th></tr>{timing}</table>
{_histogram_svg(report.latencies, "chunk latency (ms)")}
{_histogram_svg(report.ages, "chunk age at use (ms)")}
<h2>Holds</h2>
<table><tr><th>reason</th><th>times the arm stopped</th><th>ticks held</th></tr>{holds}</table>
<h2>Paths</h2>
<p>Top view (base frame x forward, y left): the executed path (black, start &#9679;) and the targets of every chunk
the arm executed (blue).</p>
{paths}
<h2>What produced it</h2>
<pre>{config}</pre>
</body></html>
"""


def _pct(value: float) -> str:
    return "n/a" if math.isnan(value) else f"{100 * value:.0f}%"


def _ms(value: float) -> str:
    return "n/a" if math.isnan(value) else f"{value:.1f}"


def _histogram_svg(values: np.ndarray, label: str, width: int = 420, height: int = 160, bins: int = 30) -> str:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return f"<p>{html.escape(label)}: no values</p>"
    # Up to the p99, the rest in the last bin: a few long stalls would squeeze every other value into one bar.
    high = float(np.percentile(finite, 99))
    low = min(float(finite.min()), high)
    counts, edges = np.histogram(np.minimum(finite, high), bins=bins, range=(low, high if high > low else low + 1))
    bar = width / bins
    top = counts.max()
    bars = "".join(
        f'<rect x="{i * bar:.1f}" y="{height - 20 - (height - 40) * c / top:.1f}" width="{bar - 1:.1f}" '
        f'height="{(height - 40) * c / top:.1f}" fill="#4a7bd0"/>'
        for i, c in enumerate(counts)
    )
    return (
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" role="img">{bars}'
        f'<text x="0" y="{height - 4}" font-size="11">{edges[0]:.1f}</text>'
        f'<text x="{width}" y="{height - 4}" font-size="11" text-anchor="end">{edges[-1]:.1f} and more</text>'
        f'<text x="{width / 2}" y="12" font-size="12" text-anchor="middle">{html.escape(label)}</text></svg>'
    )


def _path_svg(record: EpisodeRecord, size: int = 320, margin: int = 12) -> str:
    """Top view of the executed path and the chunks' planned positions, on shared axes (x up, y to the left)."""
    points = np.concatenate([record.positions, *record.plans]) if record.plans else record.positions
    low, high = points[:, :2].min(axis=0), points[:, :2].max(axis=0)
    span = max(float((high - low).max()), 0.01)
    centre = (low + high) / 2

    def xy(p: np.ndarray) -> str:
        u = size / 2 - (p[1] - centre[1]) / span * (size - 2 * margin)  # y to the left
        v = size / 2 - (p[0] - centre[0]) / span * (size - 2 * margin)  # x up
        return f"{u:.1f},{v:.1f}"

    plans = "".join(
        f'<polyline points="{" ".join(xy(p) for p in plan)}" fill="none" stroke="#4a7bd0" stroke-opacity="0.35"/>'
        for plan in record.plans
    )
    start = xy(record.positions[0]).split(",")
    return (
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{size}" height="{size}" role="img">'
        f'<rect width="{size}" height="{size}" fill="#fafafa" stroke="#ccc"/>{plans}'
        f'<polyline points="{" ".join(xy(p) for p in record.positions)}" fill="none" stroke="#111" stroke-width="1.5"/>'
        f'<circle cx="{start[0]}" cy="{start[1]}" r="4" fill="#111"/>'
        f'<text x="4" y="{size - 4}" font-size="10">{100 * span:.0f} cm across</text></svg>'
    )
