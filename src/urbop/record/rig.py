"""Run records of the two-servo rig (``urbop sim --rig servo-4bar --record DIR``) and their replay.

    RECORD/
      meta.json     format "urbop-record", kind "sim-rig", rig "servo-4bar"; urbop version, git
                    revision, dependency versions, host; how the run was set up (controller,
                    poles, ball inertia, scenario, start, duration, seed, dropout windows); the
                    controller's gains; "closed": false until the writer is closed, "complete"
                    true only when the run ran its course
      rig.json      the rig's settings in SI, exactly as the run used them (floats by repr, so
                    they read back bit for bit; --kp etc. already applied)
      steps.csv     one row per control period (:data:`RIG_STEP_COLUMNS`): the touch-panel
                    reading or why there was none (a dropout: "contact lost"; "off panel"), the
                    tilt the encoders reported, the filter's state, the bumpless-transfer flag
                    and the command, the servo goal and read-back counts, the truth
      events.jsonl  record opened, started, contact lost / regained, fell off, stopped, closed
      summary.json  the run's summary (as --out's), written when the run ends

The replay (:func:`replay_rig`) rebuilds the rig's controller from rig.json and meta.json and
feeds it, period by period, the recorded panel readings (dropouts included) and encoder tilts:
open loop, as the UR3e record's replay. With the record's settings the estimates, the transfer
flag and the commands come out bit for bit on the machine that made the record;
:data:`CROSS_HOST_TOL` states what another machine may differ by (docs/servo-rig.md).
"""

from __future__ import annotations

import csv
import json
import math
import platform
import socket
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from urbop import __version__
from urbop.errors import ConfigError, RecordError
from urbop.record.writer import RECORD_FORMAT, check_record_folder, dependency_versions, git_revision, utc_now
from urbop.runio import CsvRowWriter, JsonLinesWriter, write_json_atomic
from urbop.sim.servo_rig.loop import RIG_STEP_COLUMNS
from urbop.sim.servo_rig.rigfile import RigSpec, spec_from_dict, spec_to_dict

RIG_KIND = "sim-rig"
RIG_RECORD_VERSION = 1
FILES = {"rig": "rig.json", "steps": "steps.csv", "events": "events.jsonl", "summary": "summary.json"}

# The controller's outputs the replay recomputes and --compare sets against the record.
# The servo goals (whole counts, through the inverse linkage) follow from the command.
COMPARED = ("est_x_m", "est_y_m", "est_vx_mps", "est_vy_mps", "est_bias_x_mps2", "est_bias_y_mps2",
            "bridging", "cmd_tilt_x_rad", "cmd_tilt_y_rad", "goal_x_count", "goal_y_count")
DISCRETE = ("bridging",)
# What another machine may differ by. The inputs are recorded exactly, so only the arithmetic
# differs: the gains (scipy's expm / DARE / place through LAPACK) and the filter's 3x3 matrix
# products (BLAS) round differently on another CPU or library, by a few units in the last
# place (~1e-16 relative) per operation; the filter is stable, so that does not grow. The
# tolerances are 1e-9 in SI (1e-9 rad = 6e-8 deg; 1e-9 m = 1e-6 mm): about 20 000 times what an
# emulated other machine produces (every gain and filter matrix moved by up to 4 ulp: at most
# 5e-14, tests/test_rig_record.py), and 3e7 times below what a real change does (poles -1,-2
# for -2,-4 moves the command by up to 0.029 rad in the sample record). The transfer flag is
# discrete: no tolerance excuses a frame where it differs. NOT measured on a second host (none
# was available): the emulation stands in for it.
# The servo goals must be the same count (a 1e-9 rad change crosses a count boundary, 1.5e-3
# rad wide, in about one period in a million).
CROSS_HOST_TOL = {"est_x_m": 1e-9, "est_y_m": 1e-9, "est_vx_mps": 1e-9, "est_vy_mps": 1e-9,
                  "est_bias_x_mps2": 1e-9, "est_bias_y_mps2": 1e-9, "cmd_tilt_x_rad": 1e-9, "cmd_tilt_y_rad": 1e-9,
                  "goal_x_count": 0, "goal_y_count": 0}

_INT_COLUMNS = ("frame", "found", "bridging", "goal_x_count", "goal_y_count", "servo_x_count", "servo_y_count")
_STR_COLUMNS = ("no_contact",)
REQUIRED = ("frame", "t_s", "found", "panel_x_m", "panel_y_m", "tilt_read_x_rad", "tilt_read_y_rad",
            *COMPARED)


# -- writing ----------------------------------------------------------------------------------
class RigRecordWriter:
    """One rig run record; ``step()`` per control period, ``close()`` once (also on error)."""

    def __init__(self, folder: str | Path, *, spec: RigSpec, run: Mapping[str, Any], controller: Mapping[str, Any],
                 flush_interval_s: float = 1.0) -> None:
        self.folder = Path(folder)
        check_record_folder(self.folder)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RecordError(f"{self.folder}: cannot create the record folder ({exc.strerror})") from None
        self.meta: dict[str, Any] = {
            "format": RECORD_FORMAT, "version": RIG_RECORD_VERSION, "kind": RIG_KIND, "rig": "servo-4bar",
            "closed": False, "complete": False, "end_reason": None,
            "urbop_version": __version__, "git_revision": git_revision(),
            "python": sys.version.split()[0], "platform": platform.platform(), "host": socket.gethostname(),
            "dependencies": dependency_versions(), "started_utc": utc_now(), "ended_utc": None,
            "command_line": list(sys.argv), "clock": {"kind": "simulated", "t0_s": 0.0},
            "run": dict(run), "controller": dict(controller), "rig_file": spec.source,
            "files": dict(FILES), "step_columns": list(RIG_STEP_COLUMNS),
        }
        write_json_atomic(self.folder / FILES["rig"], spec_to_dict(spec))
        write_json_atomic(self.folder / "meta.json", self.meta)
        self.steps = CsvRowWriter(self.folder / FILES["steps"], RIG_STEP_COLUMNS, flush_interval_s)
        self.events = JsonLinesWriter(self.folder / FILES["events"])
        self._contact: bool | None = None
        self._last_t_s = math.nan
        self._closed = False
        self.event("record opened", {"kind": RIG_KIND, "folder": str(self.folder)})

    def step(self, row: Mapping[str, Any]) -> None:
        self.steps.write(row)
        self._last_t_s = row["t_s"]
        seen = bool(row["found"])
        if self._contact is not None and seen != self._contact:
            self.event("contact regained" if seen else "contact lost",
                       {"frame": row["frame"], "why": row["no_contact"]}, row["t_s"])
        self._contact = seen

    def event(self, kind: str, data: Mapping[str, Any] | None = None, t_s: float | None = None) -> None:
        self.events.write({"event": kind, "t_s": t_s, "utc": utc_now(), **(data or {})})

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self, summary: Mapping[str, Any] | None = None, *, complete: bool, end_reason: str) -> None:
        if self._closed:
            return
        self._closed = True
        self.steps.close()
        self.event("record closed", {"reason": end_reason, "complete": bool(complete)}, self._last_t_s)
        self.events.close()
        if summary is not None:
            write_json_atomic(self.folder / FILES["summary"], summary)
        self.meta.update({"closed": True, "complete": bool(complete), "end_reason": end_reason,
                          "ended_utc": utc_now(), "steps": self.steps.rows})
        write_json_atomic(self.folder / "meta.json", self.meta)

    def describe(self) -> str:
        return (f"recorded {self.folder}/: steps.csv ({self.steps.rows} control periods), events.jsonl, "
                f"rig.json, summary.json, meta.json")


# -- reading ----------------------------------------------------------------------------------
@dataclass
class RigRecord:
    path: Path
    meta: dict[str, Any]
    spec: RigSpec
    steps: list[dict[str, Any]]
    notes: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    @property
    def run(self) -> dict[str, Any]:
        return self.meta["run"]


def is_rig_record(path: str | Path) -> bool:
    """A folder whose meta.json says it is a rig record (a damaged meta.json: False, and the
    UR3e reader reports it)."""
    mp = Path(path) / "meta.json"
    try:
        meta = json.loads(mp.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return isinstance(meta, dict) and meta.get("kind") == RIG_KIND


def open_rig_record(path: str | Path, *, partial: bool = False) -> RigRecord:
    """Read and check a rig record; one :class:`RecordError` line for what is wrong."""
    p = Path(path)
    problems: list[str] = []
    notes: list[str] = []

    def problem(message: str) -> None:
        if not partial:
            raise RecordError(message + " (--partial replays what is readable)")
        problems.append(message)

    try:
        meta = json.loads((p / "meta.json").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RecordError(f"{p}/meta.json: cannot be read as JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != RECORD_FORMAT or meta.get("kind") != RIG_KIND:
        raise RecordError(f"{p}: not a servo-4bar rig record (meta.json format {meta.get('format')!r}, kind "
                          f"{meta.get('kind')!r}; expected {RECORD_FORMAT!r}, {RIG_KIND!r})"
                          if isinstance(meta, dict) else f"{p}/meta.json: expected a JSON object")
    if meta.get("version") != RIG_RECORD_VERSION:
        raise RecordError(f"{p}/meta.json: rig record version {meta.get('version')!r} (written by urbop "
                          f"{meta.get('urbop_version', '?')}); this urbop reads version {RIG_RECORD_VERSION}")
    run = meta.get("run")
    if not isinstance(run, dict) or not {"controller", "poles", "ball_k"} <= set(run):
        raise RecordError(f"{p}/meta.json: lacks the run's controller settings (run.controller, run.poles, "
                          f"run.ball_k): not a complete rig record")
    try:
        rig = json.loads((p / FILES["rig"]).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RecordError(f"{p}/{FILES['rig']}: missing: the rig's settings, without which its controller "
                          f"cannot be rebuilt") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RecordError(f"{p}/{FILES['rig']}: cannot be read as JSON ({exc})") from None
    try:
        spec = spec_from_dict(rig, f"{p}/{FILES['rig']}")
    except ConfigError as exc:
        raise RecordError(str(exc)) from None
    steps = _read_steps(p / FILES["steps"], closed=bool(meta.get("closed")), problem=problem, notes=notes)
    if not meta.get("closed"):
        problem(f"{p}: the run died before its record was closed (meta.json says closed = false): its last "
                f"rows may be missing")
    elif not meta.get("complete"):
        notes.append(f"the run did not run its course: it ended with {meta.get('end_reason')!r}")
    return RigRecord(p, meta, spec, steps, notes, problems)


def _read_steps(path: Path, *, closed: bool, problem, notes: list[str]) -> list[dict[str, Any]]:
    try:
        raw = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RecordError(f"{path}: missing: the record's control periods (panel readings, encoder tilts, "
                          f"commands) cannot be replayed without it") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RecordError(f"{path}: cannot be read as text ({exc})") from None
    lines = raw.splitlines(keepends=True)
    if not lines:
        raise RecordError(f"{path}: empty (not even a header)")
    header = next(csv.reader([lines[0]]))
    missing = [c for c in REQUIRED if c not in header]
    if missing:
        raise RecordError(f"{path}: lacks the column(s) {', '.join(missing)} (not a rig record's steps.csv)")
    body = lines[1:]
    if body and not body[-1].endswith("\n"):
        if closed:
            problem(f"{path}: the last row is incomplete although the record was closed (corrupt)")
        else:
            notes.append("the last row of steps.csv was cut by the crash and is ignored")
        body = body[:-1]
    out = []
    for lineno, values in enumerate(csv.reader(body), start=2):
        if len(values) != len(header):
            problem(f"{path}: line {lineno} has {len(values)} fields, expected {len(header)} (corrupt)")
            continue
        row: dict[str, Any] = {}
        try:
            for k, v in zip(header, values):
                if k in _STR_COLUMNS:
                    row[k] = v
                elif k in _INT_COLUMNS:
                    row[k] = int(v)
                else:
                    row[k] = math.nan if v == "" else float(v)
        except ValueError:
            problem(f"{path}: line {lineno}: column {k!r} holds {v!r}, not a number (corrupt)")
            continue
        if not math.isfinite(row["t_s"]) or (row["found"] and not (math.isfinite(row["panel_x_m"])
                                                                    and math.isfinite(row["panel_y_m"]))):
            problem(f"{path}: line {lineno}: no time, or a reading without a position (corrupt)")
            continue
        out.append(row)
    if not out:
        raise RecordError(f"{path}: holds no control periods")
    return out


# -- replay and compare ---------------------------------------------------------------------------
def make_controller(rec: RigRecord, *, controller: str | None = None, poles: Sequence[float] | None = None,
                    spec: RigSpec | None = None):
    """The rig's controller as the run built it (the record's settings unless replaced)."""
    from urbop.sim.servo_rig.control import RigController
    from urbop.sim.servo_rig.plant import plate_rate_limit

    spec = spec or rec.spec
    kind = controller or rec.run["controller"]
    if poles is None and kind == rec.run["controller"] and rec.run["poles"] is not None:
        poles = tuple(rec.run["poles"])
    return RigController(kind, spec, poles=tuple(poles) if poles is not None else None, k=float(rec.run["ball_k"]),
                         level_rate_rad_s=plate_rate_limit(spec))


def replay_rig(rec: RigRecord, ctl, *, max_frames: int | None = None) -> list[dict[str, Any]]:
    """Feed ``ctl`` the recorded readings and encoder tilts, period by period; one row each."""
    from urbop.sim.servo_rig.plant import ServoAxis

    servo = ServoAxis(ctl.spec)          # only its inverse linkage and count limits are used
    rows = []
    for st in rec.steps[:max_frames]:
        reading = (st["panel_x_m"], st["panel_y_m"]) if st["found"] else None
        cmd = ctl.update(st["t_s"], reading, (st["tilt_read_x_rad"], st["tilt_read_y_rad"]))
        sx, sy = ctl.state()
        rows.append({"frame": st["frame"], "t_s": st["t_s"], "found": st["found"],
                     "panel_x_m": st["panel_x_m"], "panel_y_m": st["panel_y_m"],
                     "est_x_m": sx[0], "est_y_m": sy[0], "est_vx_mps": sx[1], "est_vy_mps": sy[1],
                     "est_bias_x_mps2": sx[2], "est_bias_y_mps2": sy[2], "bridging": int(ctl.bridging),
                     "cmd_tilt_x_rad": cmd[0], "cmd_tilt_y_rad": cmd[1],
                     "goal_x_count": servo.counts_for_tilt(cmd[0]), "goal_y_count": servo.counts_for_tilt(cmd[1])})
    return rows


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def _diff(a: float, b: float) -> float:
    if math.isnan(a) and math.isnan(b):
        return 0.0
    if math.isnan(a) or math.isnan(b):
        return math.inf
    return abs(a - b)


def compare_rig(rec: RigRecord, rows: Sequence[dict[str, Any]], tol: Mapping[str, float] = CROSS_HOST_TOL
                ) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Recorded against recomputed, period by period: exact (bit for bit; NaN equals NaN), and
    against ``tol`` (the cross-host tolerance; any frame whose transfer flag differs fails it)."""
    worst = dict.fromkeys(tol, 0.0)
    cmp_rows = []
    identical = discrete = goals = 0
    first = None
    for old, new in zip(rec.steps, rows):
        diff = [k for k in COMPARED if not _same(old[k], new[k])]
        out = {"frame": old["frame"], "t_s": old["t_s"], "same": int(not diff), "differs_in": " ".join(diff)}
        for k in COMPARED:
            out[f"rec_{k}"], out[f"new_{k}"] = old[k], new[k]
        cmp_rows.append(out)
        discrete += any(k in diff for k in DISCRETE)
        goals += any(k in diff for k in ("goal_x_count", "goal_y_count"))
        for k in worst:
            worst[k] = max(worst[k], _diff(old[k], new[k]))
        if not diff:
            identical += 1
        elif first is None:
            first = {"frame": old["frame"], "t_s": old["t_s"], "fields": diff}
    n = len(cmp_rows)
    over = {k: d for k, d in worst.items() if not d <= tol[k]}
    return {"frames": n, "identical_frames": identical, "differing_frames": n - identical,
            "identical": n > 0 and identical == n, "transfer_flag_mismatches": discrete,
            "goal_count_mismatches": goals,
            "first_difference": first, "max_abs_difference": worst,
            "cross_host_tolerance": dict(tol), "within_tolerance": n > 0 and not over and discrete == 0,
            "beyond_tolerance": over,
            "note": "exact comparison (bit for bit; NaN equals NaN), and the stated cross-host tolerance (SI); "
                    "a frame whose bumpless-transfer flag differs is never within it"}, cmp_rows
