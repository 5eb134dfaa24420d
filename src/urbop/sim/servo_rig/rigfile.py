"""The rig file: link lengths, servo, plate, panel and control settings of the two-servo rig.

TOML at the edges (mm, deg, rpm, inches), SI in the dataclasses. Unknown sections or keys,
missing keys and wrong types are a :class:`~urbop.errors.ConfigError` naming the key.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from urbop.errors import ConfigError
from urbop.sim.servo_rig.linkage import Linkage, LinkageError, inverse_branch, plate_angle, servo_angle

DEFAULT_RIG_FILE = Path(__file__).resolve().parents[4] / "calibration" / "servo_4bar_rig.toml"


@dataclass(frozen=True)
class RigSpec:
    linkage: Linkage
    branch: int                  # forward branch (eq. 18 sign)
    inverse_branch: int          # the servo_angle branch consistent with it
    servo_speed_rad_s: float     # no-load speed
    counts_per_rev: int
    range_rad: float             # plate tilt range (+-)
    pivot_offset_m: float        # rotation centre below the panel surface
    panel_size_m: tuple[float, float]
    panel_rate_hz: float
    panel_noise_m: float
    panel_resolution_m: tuple[float, float]
    control_rate_hz: float
    poles: tuple[float, float]
    lqr_q: tuple[float, float]
    lqr_r: float
    pid: tuple[float, float, float]
    bias_sigma_mps2: float
    lost_after_s: float
    source: str = ""

    @property
    def count_rad(self) -> float:
        """One encoder count (rad)."""
        return 2.0 * math.pi / self.counts_per_rev


_KEYS = {
    "linkage": {"crank_mm", "plate_arm_mm", "servo_x_mm", "servo_below_mm", "branch"},
    "servo": {"no_load_rpm", "counts_per_rev"},
    "plate": {"range_deg", "pivot_offset_mm", "panel_diagonal_in", "panel_aspect"},
    "panel": {"rate_hz", "noise_mm", "adc_bits"},
    "control": {"rate_hz", "poles", "lqr_q", "lqr_r", "pid", "bias_sigma_mps2", "lost_after_s"},
}


def _num(where: str, v: Any, *, positive: bool = True) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{where} = {v!r}: expected a number")
    if positive and v <= 0:
        raise ConfigError(f"{where} = {v!r}: expected a positive number")
    return float(v)


def _nums(where: str, v: Any, n: int, *, positive: bool = True) -> tuple[float, ...]:
    if not isinstance(v, list) or len(v) != n:
        raise ConfigError(f"{where} = {v!r}: expected a list of {n} numbers")
    return tuple(_num(where, x, positive=positive) for x in v)


def load_rig(path: Path | None = None) -> RigSpec:
    """Read and check a rig file (default: calibration/servo_4bar_rig.toml)."""
    path = Path(path) if path is not None else DEFAULT_RIG_FILE
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"rig file {path}: not found (expected a TOML file like "
                          f"calibration/servo_4bar_rig.toml)") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"rig file {path}: cannot read it as TOML ({e})") from None
    for sec, val in data.items():
        if sec not in _KEYS:
            raise ConfigError(f"rig file {path}: unknown section [{sec}] (expected {', '.join(sorted(_KEYS))})")
        if not isinstance(val, dict):
            raise ConfigError(f"rig file {path}: {sec} must be a [section]")
        unknown = set(val) - _KEYS[sec]
        if unknown:
            raise ConfigError(f"rig file {path}: unknown key {sec}.{sorted(unknown)[0]} "
                              f"(expected one of {', '.join(sorted(_KEYS[sec]))})")
        missing = _KEYS[sec] - set(val)
        if missing:
            raise ConfigError(f"rig file {path}: missing key {sec}.{sorted(missing)[0]}")
    missing_secs = set(_KEYS) - set(data)
    if missing_secs:
        raise ConfigError(f"rig file {path}: missing section [{sorted(missing_secs)[0]}]")
    k, s, p, n, c = (data[x] for x in ("linkage", "servo", "plate", "panel", "control"))
    lk = Linkage(L=_num("linkage.crank_mm", k["crank_mm"]) / 1e3,
                 Lc=_num("linkage.plate_arm_mm", k["plate_arm_mm"]) / 1e3,
                 Ls=_num("linkage.servo_x_mm", k["servo_x_mm"]) / 1e3,
                 h=_num("linkage.servo_below_mm", k["servo_below_mm"], positive=False) / 1e3)
    branch = k["branch"]
    if branch not in (1, -1) or isinstance(branch, bool):
        raise ConfigError(f"rig file {path}: linkage.branch = {branch!r}: expected 1 or -1")
    counts = s["counts_per_rev"]
    if not isinstance(counts, int) or isinstance(counts, bool) or counts < 2:
        raise ConfigError(f"rig file {path}: servo.counts_per_rev = {counts!r}: expected an integer >= 2")
    bits = n["adc_bits"]
    if not isinstance(bits, int) or isinstance(bits, bool) or not 1 <= bits <= 24:
        raise ConfigError(f"rig file {path}: panel.adc_bits = {bits!r}: expected an integer 1..24")
    rng = math.radians(_num("plate.range_deg", p["range_deg"]))
    if rng >= math.pi / 2:
        raise ConfigError(f"rig file {path}: plate.range_deg = {p['range_deg']}: expected less than 90")
    aw, ah = _nums("plate.panel_aspect", p["panel_aspect"], 2)
    diag = _num("plate.panel_diagonal_in", p["panel_diagonal_in"]) * 0.0254
    size = (diag * aw / math.hypot(aw, ah), diag * ah / math.hypot(aw, ah))
    poles = _nums("control.poles", c["poles"], 2, positive=False)
    if any(x >= 0 for x in poles):
        raise ConfigError(f"rig file {path}: control.poles = {list(poles)}: expected negative (stable) poles")
    try:
        inv = inverse_branch(lk, branch)
        # The whole plate range must be reachable, both ways, in this assembly mode.
        for deg in range(-int(math.degrees(rng)), int(math.degrees(rng)) + 1):
            th = math.radians(deg)
            if abs(plate_angle(servo_angle(th, lk, inv), lk, branch) - th) > 1e-9:
                raise LinkageError(f"plate tilt {deg} deg is not reached in branch {branch:+d}")
    except LinkageError as e:
        raise ConfigError(f"rig file {path}: {e}") from None
    return RigSpec(
        linkage=lk, branch=branch, inverse_branch=inv,
        servo_speed_rad_s=_num("servo.no_load_rpm", s["no_load_rpm"]) * 2.0 * math.pi / 60.0,
        counts_per_rev=counts, range_rad=rng,
        pivot_offset_m=_num("plate.pivot_offset_mm", p["pivot_offset_mm"], positive=False) / 1e3,
        panel_size_m=size, panel_rate_hz=_num("panel.rate_hz", n["rate_hz"]),
        panel_noise_m=_num("panel.noise_mm", n["noise_mm"], positive=False) / 1e3,
        panel_resolution_m=(size[0] / 2 ** bits, size[1] / 2 ** bits),
        control_rate_hz=_num("control.rate_hz", c["rate_hz"]), poles=poles,  # type: ignore[arg-type]
        lqr_q=_nums("control.lqr_q", c["lqr_q"], 2),  # type: ignore[arg-type]
        lqr_r=_num("control.lqr_r", c["lqr_r"]),
        pid=_nums("control.pid", c["pid"], 3, positive=False),  # type: ignore[arg-type]
        bias_sigma_mps2=_num("control.bias_sigma_mps2", c["bias_sigma_mps2"], positive=False),
        lost_after_s=_num("control.lost_after_s", c["lost_after_s"]), source=str(path))


# -- exact SI form (run records) -----------------------------------------------------------------
_TUPLES = {"panel_size_m": 2, "panel_resolution_m": 2, "poles": 2, "lqr_q": 2, "pid": 3}
_INTS = ("branch", "inverse_branch", "counts_per_rev")


def spec_to_dict(spec: RigSpec) -> dict[str, Any]:
    """The spec in SI, as JSON-ready values that read back bit for bit (floats by ``repr``)."""
    from dataclasses import asdict

    d = asdict(spec)
    for k, n in _TUPLES.items():
        d[k] = list(d[k])
    return d


def spec_from_dict(d: Any, where: str) -> RigSpec:
    """The inverse of :func:`spec_to_dict`; a :class:`ConfigError` naming the first wrong key."""
    from dataclasses import fields

    if not isinstance(d, dict):
        raise ConfigError(f"{where}: expected a JSON object of the rig's settings")
    names = [f.name for f in fields(RigSpec)]
    unknown = sorted(set(d) - set(names))
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r} (a record of another urbop version?)")
    missing = [n for n in names if n not in d and n != "source"]
    if missing:
        raise ConfigError(f"{where}: missing key {missing[0]!r}")
    lk = d["linkage"]
    if not isinstance(lk, dict) or set(lk) != {"L", "Lc", "Ls", "h"}:
        raise ConfigError(f"{where}: linkage = {lk!r}: expected L, Lc, Ls and h in metres")
    kw: dict[str, Any] = {"linkage": Linkage(**{k: _num(f"{where}: linkage.{k}", v, positive=k != "h")
                                                for k, v in lk.items()})}
    for n in names:
        if n in ("linkage", "source"):
            continue
        v = d[n]
        if n in _TUPLES:
            kw[n] = _nums(f"{where}: {n}", v, _TUPLES[n], positive=False)
        elif n in _INTS:
            if not isinstance(v, int) or isinstance(v, bool):
                raise ConfigError(f"{where}: {n} = {v!r}: expected an integer")
            kw[n] = v
        else:
            kw[n] = _num(f"{where}: {n}", v, positive=False)
    kw["source"] = str(d.get("source", ""))
    return RigSpec(**kw)
