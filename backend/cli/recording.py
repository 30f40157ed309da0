"""``csr recording info FILE`` and ``csr recording export FILE --csv DIR``: what an MCAP recording
holds, and its snapshots and events as CSV.

``info`` prints the topics (messages, schema), the time span, the snapshot rate, the events and
whether the file is whole (``complete``) or torn and read up to its last whole chunk
(``truncated``). ``export`` writes ``DIR/angles.csv`` (t_s, wall_time_s, the 12 measured and
12 desired joint angles in degrees, the table's measured and desired position in mm),
``DIR/tensions.csv`` (t_s, the 18 measured and 18 desired tensions in N) and ``DIR/events.csv``
(t_s, wall_time_s, kind, message, job); ``t_s`` is s from the first snapshot, ``wall_time_s``
s since the epoch, a missing reading an empty cell. Both read the file as the replay does
(:mod:`backend.recording.replay`): by its indexes, one chunk in memory at a time.
"""

from __future__ import annotations

import argparse
import csv
import math
from datetime import datetime
from pathlib import Path

NAME = "recording"
HELP = "show what an MCAP recording holds, or export its snapshots and events as CSV"


def configure(parser: argparse.ArgumentParser):
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    info = actions.add_parser("info", help="topics, time span, snapshot rate, events, complete or truncated",
                              description="What an MCAP recording holds: topics (messages, schema), start, end "
                                          "and duration, snapshot rate, events, complete or truncated.")
    info.add_argument("file", metavar="FILE", help="an MCAP recording (data_dir/recordings/*.mcap)")
    export = actions.add_parser("export", help="write angles.csv (deg, mm), tensions.csv (N) and events.csv",
                                description="Write the recording's snapshots and events as CSV files: "
                                            "angles.csv (deg, table in mm), tensions.csv (N), events.csv.")
    export.add_argument("file", metavar="FILE", help="an MCAP recording (data_dir/recordings/*.mcap)")
    export.add_argument("--csv", metavar="DIR", required=True, type=Path,
                        help="folder the CSV files are written to (created if missing)")

    def run(args: argparse.Namespace) -> int:
        idx = _index(Path(args.file))
        if args.action == "info":
            print(info_text(idx))
            return 0
        for path, rows in export_csv(idx, args.csv).items():
            print(f"{path}: {rows} rows")
        return 0

    return run


def _index(path: Path):
    """The recording's replay index; ValueError naming the problem for anything but a readable MCAP file."""
    from backend.recording import replay

    if not path.exists():
        raise ValueError(f"{path}: no such file")
    if path.is_dir():
        raise ValueError(f"{path}: is a folder, not an MCAP file")
    try:
        return replay.index(path)
    except replay.ReplayError as exc:
        raise ValueError(f"{path}: {exc.reason}") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot be read ({exc.strerror or exc})") from None


def _when(t: float | None) -> str:
    if t is None:
        return "-"
    return f"{datetime.fromtimestamp(t).astimezone().isoformat(timespec='milliseconds')} ({t:.3f} s since the epoch)"


def info_text(idx) -> str:
    """The report ``csr recording info`` prints."""
    state = "complete" if idx.complete else "incomplete (torn)"
    read = ("read in order up to its last whole chunk: truncated" if idx.truncated
            else "read from its summary and indexes: not truncated")
    lines = [f"{idx.path}  ({idx.size / 1e6:.2f} MB, {len(idx.chunks)} chunks)",
             f"  file       {state}; {read}",
             f"  start      {_when(idx.start_time)}",
             f"  end        {_when(idx.end_time)}",
             f"  duration   {idx.duration_s:.3f} s",
             f"  snapshots  {idx.snapshots}" + ("" if idx.rate_hz is None else f" at {idx.rate_hz:.2f} Hz (median)"),
             f"  events     {len(idx.events)}",
             f"  robot      {idx.robot_model or 'no robot model recorded'}",
             "  topics"]
    width = max((len(t) for t in idx.topics), default=0)
    for topic, count in sorted(idx.topics.items()):
        lines.append(f"    {topic:<{width}}  {count:8d} messages  schema {idx.schemas.get(topic) or '-'}")
    for e in idx.events[:50]:
        lines.append(f"    {e.t_s:10.3f} s  {e.kind}: {e.message}" + (f" (job {e.job})" if e.job else ""))
    if len(idx.events) > 50:
        lines.append(f"    ... and {len(idx.events) - 50} more events")
    return "\n".join(lines)


def _cells(values, scale: float, digits: int, n: int) -> list[str]:
    """``n`` numbers times ``scale`` as text (an empty cell for a missing or malformed one)."""
    out = []
    for k in range(n):
        try:
            v = float(values[k]) * scale
        except (TypeError, ValueError, IndexError, KeyError):
            out.append("")
            continue
        out.append(f"{v:.{digits}f}" if math.isfinite(v) else "")
    return out


def _flat_angles(rows) -> list:
    """6 rows [alpha_i, beta_i] as alpha_1, beta_1, ..., beta_6 (malformed: [])."""
    try:
        return [a for row in rows for a in row]
    except TypeError:
        return []


def export_csv(idx, directory: Path) -> dict[Path, int]:
    """Write ``angles.csv``, ``tensions.csv`` and ``events.csv`` into ``directory`` (see the
    module docstring); returns the data rows written per file. ValueError if ``directory`` is
    a file or cannot be made."""
    from backend.recording.replay import iter_snapshots
    from model.params import ANGLE_NAMES, N_CABLES

    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise ValueError(f"--csv: {directory} is a file, not a folder")
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"--csv: cannot make the folder {directory} ({exc.strerror or exc})") from None
    deg = 180.0 / math.pi
    n_angles = len(ANGLE_NAMES)
    cables = [f"C{j + 1}" for j in range(N_CABLES)]
    paths = {name: directory / f"{name}.csv" for name in ("angles", "tensions", "events")}
    rows = dict.fromkeys(paths.values(), 0)
    try:
        with open(paths["angles"], "w", newline="") as fa, open(paths["tensions"], "w", newline="") as ft:
            angles, tensions = csv.writer(fa), csv.writer(ft)
            angles.writerow(["t_s", "wall_time_s", *(f"{n}_measured_deg" for n in ANGLE_NAMES),
                             *(f"{n}_desired_deg" for n in ANGLE_NAMES), "table_measured_mm", "table_desired_mm"])
            tensions.writerow(["t_s", *(f"{c}_measured_N" for c in cables), *(f"{c}_desired_N" for c in cables)])
            for t_s, m in iter_snapshots(idx):
                wall = m.get("wall_time")
                angles.writerow([f"{t_s:.6f}", f"{wall:.6f}" if isinstance(wall, (int, float)) else "",
                                 *_cells(_flat_angles(m.get("measured_angles")), deg, 6, n_angles),
                                 *_cells(_flat_angles(m.get("desired_angles")), deg, 6, n_angles),
                                 *_cells([m.get("table_measured"), m.get("table_desired")], 1e3, 4, 2)])
                tensions.writerow([f"{t_s:.6f}", *_cells(m.get("measured_tensions"), 1.0, 4, N_CABLES),
                                   *_cells(m.get("desired_tensions"), 1.0, 4, N_CABLES)])
                rows[paths["angles"]] += 1
                rows[paths["tensions"]] += 1
        with open(paths["events"], "w", newline="") as fe:
            events = csv.writer(fe)
            events.writerow(["t_s", "wall_time_s", "kind", "message", "job"])
            for e in idx.events:
                events.writerow([f"{e.t_s:.6f}", "" if e.wall_time is None else f"{e.wall_time:.6f}", e.kind,
                                 e.message, e.job or ""])
                rows[paths["events"]] += 1
    except OSError as exc:
        raise ValueError(f"--csv: cannot write into {directory} ({exc.strerror or exc})") from None
    return rows
