"""Parameter and state pytrees, Table 2 defaults, and the one table of ranges and units.

Every physical value the simulator reads is a leaf of :class:`RunParams`, so it is traced by JAX
and one compilation serves a whole sweep.  Derived quantities (``rho * g``, the VBM force limit,
the initial depth) are computed by functions, never stored, so sweeping a part always changes the
result.  The :data:`PARAMETERS` table is what validation, the CLI and the docs read.

Paper: Bravo Pinto et al., "Variable Structure Depth Controller for Energy Savings in an
Underwater Device: Proof of Stability", Actuators 2025, 14(7), 340 (Table 2); signs as in
``docs/MODEL.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

N_STEPS_MAX = 4
"""Number of step-disturbance slots per run (unused slots have zero amplitude)."""


@dataclass(frozen=True)
class ParamSpec:
    """One simulator parameter: default, allowed range, unit and meaning."""

    name: str
    default: float
    lo: float
    hi: float
    unit: str
    doc: str
    lo_open: bool = False
    hi_open: bool = False
    integer: bool = False
    static: bool = False  # changes the compiled program (not a traced leaf)

    def range_text(self) -> str:
        left = "(" if self.lo_open else "["
        right = ")" if self.hi_open else "]"
        lo = _fmt(self.lo)
        hi = _fmt(self.hi)
        kind = "integer in " if self.integer else ""
        return f"{kind}{left}{lo}, {hi}{right}" + (f" {self.unit}" if self.unit else "")

    def contains(self, value: float) -> bool:
        if not math.isfinite(value):
            return False
        if self.integer and value != int(value):
            return False
        above = value > self.lo if self.lo_open else value >= self.lo
        below = value < self.hi if self.hi_open else value <= self.hi
        return above and below


def _fmt(x: float) -> str:
    if x == math.inf:
        return "inf"
    if x == -math.inf:
        return "-inf"
    return f"{x:g}"


BATTERY_V = 14.8
"""Battery voltage of the prototype [V] (paper §4.5): the largest admissible U_switch."""

_SPECS = [
    # controller (paper §3, Table 1)
    ParamSpec("u_switch_v", 14.0, 0.0, BATTERY_V, "V",
              "VSC switching voltage U_switch; at most the battery voltage battery_v", lo_open=True),
    ParamSpec("a_m", 0.5, 0.0, 100.0, "m", "depth dead band a (Table 1)", lo_open=True),
    ParamSpec("b_n", 0.035, 0.0, 3.5, "N", "net-force band b (Table 1)", lo_open=True),
    # mission
    ParamSpec("z_ref_m", 50.0, 0.0, 1000.0, "m", "depth reference Z_ref (positive down)"),
    ParamSpec("e0_m", 1.0, -1000.0, 1000.0, "m",
              "initial depth error E0 = Z_ref - Z(0); the run starts at rest (F_net(0) = 0 unless start = neutral)"),
    # constant external disturbance
    ParamSpec("f_dist_n", 0.0, -100.0, 100.0, "N", "constant external disturbance force F_dist (upward +)"),
    # sampling and horizon
    ParamSpec("ts_s", 0.1, 0.0, 60.0, "s", "controller sample period (zero-order hold)", lo_open=True),
    ParamSpec("substeps", 1, 1, 1000, "", "RK4 steps per control period", integer=True, static=True),
    ParamSpec("horizon_s", 3600.0, 0.0, 1.0e7, "s", "simulated time", lo_open=True),
    ParamSpec("use_observer", 0, 0, 1, "",
              "1: the controller uses the disturbance observer's F_net, V and a filtered depth; 0: exact state",
              integer=True, static=True),
    # plant, Table 2
    ParamSpec("A_m2", 7.7e-3, 0.0, 1.0, "m^2", "piston area A", lo_open=True),
    ParamSpec("K1", 4.44e-4, 0.0, 1.0, "m s^-1 V^-1", "actuator velocity gain K1", lo_open=True),
    ParamSpec("K2", 7.9355e3, 0.0, 1.0e6, "m s^-1 m^-3", "velocity gain K2", lo_open=True),
    ParamSpec("kz_ku", 3.31e-2, 0.0, 10.0, "V m^-1", "pressure-load voltage per metre kz/ku"),
    ParamSpec("T2_s", 36.3, 0.0, 1.0e4, "s", "velocity time constant T2", lo_open=True),
    ParamSpec("psi", 3.4e-7, 0.0, 1.0e-3, "m^3 m^-1", "hull compression volume per metre psi"),
    ParamSpec("rho", 1.0e3, 0.0, 2.0e3, "kg m^-3", "water density rho", lo_open=True),
    ParamSpec("g", 9.81, 0.0, 100.0, "m s^-2", "gravity g", lo_open=True),
    # physical limits
    ParamSpec("vbm_volume_m3", 350e-6, 0.0, 1.0, "m^3",
              "VBM volume stroke each way about neutral (force limit rho*g*vbm_volume_m3)", lo_open=True),
    ParamSpec("battery_v", BATTERY_V, 0.0, 1000.0, "V", "battery voltage: |U| limit", lo_open=True),
    # DC-motor drive (assumption, docs/energy.md): i = i0*sign(U) + (kz/ku)*Z/R while moving, with
    # R = drive_efficiency*(kz/ku)/(rho g K1 A) so that no parameter set makes energy
    ParamSpec("drive_efficiency", 0.5, 0.0, 1.0, "",
              "pump-and-gear efficiency of the VBM drive; fixes the winding resistance "
              "R = drive_efficiency*(kz/ku)/(rho*g*K1*A) of the reduced model (energy model)", lo_open=True),
    ParamSpec("motor_r_ohm", 0.0, 0.0, 100.0, "ohm",
              "winding resistance R override (0: derived from drive_efficiency); at most (kz/ku)/(rho*g*K1*A), "
              "0.987 ohm for Table 2, above which the drive would make energy"),
    ParamSpec("motor_i0_a", 0.5, 0.0, 10.0, "A", "motor no-load current i0 (energy model)"),
    ParamSpec("brake_release_j", 0.0, 0.0, 1.0e4, "J", "energy of one brake release (solenoid or clutch)"),
    # controller selection and PID-based baselines (sign: U = -(kp E + ki int E + kd dE/dt + kf F_net))
    ParamSpec("controller_id", 0.0, 0.0, 1.0, "", "0: VSC (Table 1); 1: PID-based baseline", integer=True),
    ParamSpec("pid_kp", 5.0, 0.0, 1000.0, "V/m", "PID proportional gain on E"),
    ParamSpec("pid_ki", 0.0, 0.0, 1000.0, "V/(m s)", "PID integral gain on E (conditional-integration anti-windup)"),
    ParamSpec("pid_kd", 50.0, 0.0, 1.0e5, "V s/m", "PID derivative gain on dE/dt = -V (derivative on measurement)"),
    ParamSpec("pid_kf", 0.0, 0.0, 1.0e4, "V/N", "F_net feedback gain (0: plain PID; > 0: the F_net-feedback variant)"),
    ParamSpec("pid_u_min_v", 1.0, 0.0, 14.8, "V", "PID brake threshold: brake on while |U| < this (or |E| < a)"),
    # disturbance observer (Luenberger on Z, V, F_dist; discrete poles exp(-p ts)) and depth sensor
    ParamSpec("obs_p1_rad_s", 0.10, 0.0, 100.0, "rad/s", "observer pole 1 at s = -obs_p1_rad_s", lo_open=True),
    ParamSpec("obs_p2_rad_s", 0.12, 0.0, 100.0, "rad/s", "observer pole 2 at s = -obs_p2_rad_s", lo_open=True),
    ParamSpec("obs_p3_rad_s", 0.14, 0.0, 100.0, "rad/s", "observer pole 3 at s = -obs_p3_rad_s", lo_open=True),
    ParamSpec("obs_psi_scale", 1.0, 0.0, 10.0, "", "observer's model psi / true psi (1: no mismatch)"),
    ParamSpec("depth_quant_m", 0.0, 0.0, 1.0, "m", "depth sensor resolution (0: none; Bar30-class ~0.002 m)"),
    ParamSpec("depth_noise_m", 0.0, 0.0, 1.0, "m", "depth sensor noise, 1 sigma (0: none)"),
    ParamSpec("noise_seed", 0.0, 0.0, 2.0 ** 24, "", "sensor noise seed (sweeps derive one per run)", integer=True),
    # divergence criteria (metrics 'diverged', 'diverged_at_s')
    ParamSpec("div_depth_m", 150.0, 0.0, 1.0e4, "m", "diverged when Z exceeds this depth", lo_open=True),
    ParamSpec("div_error_m", 50.0, 0.0, 1.0e4, "m", "diverged when |E| exceeds this", lo_open=True),
    ParamSpec("div_surface", 1.0, 0.0, 1.0, "",
              "1: diverged when the vehicle surfaces (Z < 0); 0: surfacing allowed", integer=True),
    # time-varying disturbances (paper: constant; docs/MODEL.md: waves, load steps, salinity ramps)
    ParamSpec("sine_amp_n", 0.0, 0.0, 100.0, "N", "wave disturbance amplitude"),
    ParamSpec("sine_period_s", 10.0, 0.0, 1.0e6, "s", "wave disturbance period", lo_open=True),
    ParamSpec("sine_phase_rad", 0.0, -2 * math.pi, 2 * math.pi, "rad", "wave disturbance phase"),
    ParamSpec("ramp_start_s", 0.0, 0.0, 1.0e7, "s", "ramp disturbance start time"),
    ParamSpec("ramp_end_s", 1.0, 0.0, 1.0e7, "s", "ramp disturbance end time (> ramp_start_s)"),
    ParamSpec("ramp_delta_n", 0.0, -100.0, 100.0, "N", "ramp disturbance total change"),
]
_SPECS += [
    ParamSpec(f"step{i}_time_s", 0.0, 0.0, 1.0e7, "s", f"time of load step {i}") for i in range(N_STEPS_MAX)
]
_SPECS += [
    ParamSpec(f"step{i}_n", 0.0, -100.0, 100.0, "N", f"force change of load step {i}") for i in range(N_STEPS_MAX)
]

PARAMETERS: dict[str, ParamSpec] = {s.name: s for s in _SPECS}
"""Every simulator parameter by name (the names of ``--set`` and of experiment files)."""

STATIC_NAMES = tuple(s.name for s in _SPECS if s.static)


class RunParams(NamedTuple):
    """Traced parameters of one run (scalars) or of a batch (each leaf shape ``(N,)``; the
    step-disturbance leaves ``(N, N_STEPS_MAX)``).  Units as in :data:`PARAMETERS`."""

    u_switch_v: Any
    a_m: Any
    b_n: Any
    z_ref_m: Any
    e0_m: Any
    f_dist_n: Any
    ts_s: Any
    horizon_s: Any
    A_m2: Any
    K1: Any
    K2: Any
    kz_ku: Any
    T2_s: Any
    psi: Any
    rho: Any
    g: Any
    vbm_volume_m3: Any
    battery_v: Any
    drive_efficiency: Any
    motor_r_ohm: Any
    motor_i0_a: Any
    brake_release_j: Any
    controller_id: Any
    pid_kp: Any
    pid_ki: Any
    pid_kd: Any
    pid_kf: Any
    pid_u_min_v: Any
    obs_p1_rad_s: Any
    obs_p2_rad_s: Any
    obs_p3_rad_s: Any
    obs_psi_scale: Any
    depth_quant_m: Any
    depth_noise_m: Any
    noise_seed: Any
    div_depth_m: Any
    div_error_m: Any
    div_surface: Any
    sine_amp_n: Any
    sine_period_s: Any
    sine_phase_rad: Any
    ramp_start_s: Any
    ramp_end_s: Any
    ramp_delta_n: Any
    step_times_s: Any
    step_n: Any


class PlantState(NamedTuple):
    """Plant state x = (Z, V, F) of docs/MODEL.md: depth [m, down +], speed dZ/dt [m/s], VBM force [N]."""

    z_m: Any
    v_mps: Any
    f_vbm_n: Any


_SCALAR_FIELDS = tuple(f for f in RunParams._fields if f not in ("step_times_s", "step_n"))


class ParameterError(ValueError):
    """A parameter is unknown or outside its allowed range; the message names it and the range."""


def validate_value(name: str, value: float) -> float:
    """Return ``value`` as float if ``name`` is a known parameter and ``value`` is in its range."""
    spec = PARAMETERS.get(name)
    if spec is None:
        raise ParameterError(f"unknown parameter '{name}'; known: {', '.join(sorted(PARAMETERS))}")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"parameter '{name}' must be a number in {spec.range_text()}, got {value!r}") from None
    if not spec.contains(x):
        raise ParameterError(f"parameter '{name}' = {value!r} is outside its allowed range {spec.range_text()}")
    return x


def _validate_array(name: str, arr: np.ndarray) -> None:
    spec = PARAMETERS[name]
    a = np.atleast_1d(arr).ravel()
    ok = np.isfinite(a)
    ok &= (a > spec.lo) if spec.lo_open else (a >= spec.lo)
    ok &= (a < spec.hi) if spec.hi_open else (a <= spec.hi)
    if spec.integer:
        ok &= a == np.round(a)
    if not np.all(ok):
        validate_value(name, float(a[~ok][0]))  # raises with the offending value


MAX_PERIODS = 2**31 - 2**16
"""Most control periods in one run: the loop's step counter is an int32, and the leap engine's
sample indices run up to 2^15 past a run's last sample (a descent's far end before it is refused;
the barrier search's neighbours), so they must fit too."""


def check_consistency(values: dict[str, Any]) -> None:
    """Cross-parameter checks on a dict of (possibly array) values; raises ParameterError."""
    v = {k: np.asarray(x, dtype=float) for k, x in values.items()}
    if np.any(v["u_switch_v"] > v["battery_v"]):
        raise ParameterError(
            f"parameter 'u_switch_v' must be in (0, battery_v] = (0, {float(np.min(v['battery_v'])):g}] V "
            f"(battery limit); got {float(np.max(v['u_switch_v'])):g}"
        )
    z0 = v["z_ref_m"] - v["e0_m"]
    if np.any(z0 < 0):
        raise ParameterError(
            "parameter 'e0_m' must be in [z_ref_m - div_depth_m, z_ref_m] so that the start depth "
            f"Z(0) = z_ref_m - e0_m is >= 0; got Z(0) = {float(np.min(z0)):g} m"
        )
    if np.any(z0 > v["div_depth_m"]):
        raise ParameterError(
            "parameter 'e0_m' must be in [z_ref_m - div_depth_m, z_ref_m]: the start depth "
            f"Z(0) = {float(np.max(z0)):g} m is beyond div_depth_m"
        )
    f0 = v["psi"] * v["rho"] * v["g"] * z0 - v["f_dist_n"]
    f_lim = v["rho"] * v["g"] * v["vbm_volume_m3"]
    if np.any(np.abs(f0) > f_lim):
        raise ParameterError(
            "parameter 'f_dist_n' must be in [psi*rho*g*Z(0) - rho*g*vbm_volume_m3, psi*rho*g*Z(0) + "
            "rho*g*vbm_volume_m3]: the start at F_net = 0 needs the VBM force F(0) = psi*rho*g*Z(0) - f_dist_n "
            f"within the volume stops (|F| <= {float(np.min(f_lim)):g} N); got |F(0)| = {float(np.max(np.abs(f0))):g} N"
        )
    r_max = v["kz_ku"] / (v["rho"] * v["g"] * v["K1"] * v["A_m2"])
    if np.any((v["motor_r_ohm"] > 0) & (v["motor_r_ohm"] > r_max * (1 + 1e-12))):
        raise ParameterError(
            "parameter 'motor_r_ohm' must be 0 (derive R from drive_efficiency) or in (0, (kz/ku)/(rho*g*K1*A)] = "
            f"(0, {float(np.min(r_max)):.4g}] ohm: a larger R would put more hydraulic work into the water than the "
            f"battery supplies (efficiency > 1); got {float(np.max(v['motor_r_ohm'])):g}")
    if np.any(v["ramp_end_s"] <= v["ramp_start_s"]):
        raise ParameterError("parameter 'ramp_end_s' must be > ramp_start_s")
    if np.any(v["ts_s"] > v["horizon_s"]):
        raise ParameterError("parameter 'ts_s' must be in (0, horizon_s]")
    periods = np.round(v["horizon_s"] / v["ts_s"])
    if np.any(periods > MAX_PERIODS):
        raise ParameterError(
            f"parameters 'horizon_s' / 'ts_s' must give at most {MAX_PERIODS} control periods (int32 step counter); "
            f"got {float(np.max(periods)):.3g}: raise ts_s or shorten horizon_s")


def check_representable(p: RunParams, dtype: str, varying: RunParams | None = None) -> None:
    """Every parameter with an open lower bound of 0 (U_switch, the bands a and b, ts, the horizon,
    the plant's gains and areas: divisors, or a command that must not vanish) stays above 0 in the
    run's ``dtype``.  A value below the dtype's smallest normal number (1.2e-38 in float32, 2.2e-308
    in float64) rounds to 0 or to a subnormal, and XLA's CPU backend treats subnormal operands as
    0.  Raises ParameterError naming the parameter, its value, its range and the dtype's limit.
    ``varying``: which leaves vary per run (the others are checked at their first value)."""
    real = np.dtype(dtype)
    tiny = float(np.finfo(real).tiny)
    for i, name in enumerate(RunParams._fields):
        spec = PARAMETERS.get(name)
        if spec is None or not spec.lo_open or spec.lo != 0.0:
            continue
        x = np.asarray(p[i], dtype=float)
        if varying is not None and not varying[i]:
            x = x.reshape(-1)[:1]
        bad = np.abs(x.astype(real)) < tiny
        if np.any(bad):
            value = float(x[bad].flat[0])
            raise ParameterError(
                f"parameter '{name}' = {value:g} is outside its allowed range {spec.range_text()} in {dtype}: "
                f"{dtype} holds it only from {tiny:g} {spec.unit} up (below, it rounds to 0 or to a subnormal "
                f"number, which the CPU treats as 0)")


def defaults() -> dict[str, float]:
    """Default value of every parameter (Table 2 for the plant)."""
    return {s.name: s.default for s in _SPECS}


def make_params(values: dict[str, Any] | None = None, **overrides: Any) -> tuple[RunParams, dict[str, Any]]:
    """Validated :class:`RunParams` (numpy leaves) from defaults updated by ``values``/``overrides``.

    Values may be scalars or 1-D arrays (a batch); scalars broadcast to the batch length.
    Returns ``(params, static)`` where ``static`` holds the compile-time options (``substeps``).
    """
    merged: dict[str, Any] = defaults()
    for k, x in {**(values or {}), **overrides}.items():
        if k not in PARAMETERS:
            validate_value(k, 0.0)  # raises the unknown-name error
        try:
            arr = np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            validate_value(k, x)  # raises the not-a-number error
            raise
        _validate_array(k, arr)
        merged[k] = arr
    check_consistency(merged)
    static = {k: int(np.asarray(merged.pop(k)).ravel()[0]) for k in STATIC_NAMES}
    for k in STATIC_NAMES:
        if k in (values or {}) or k in overrides:
            arr = np.atleast_1d(np.asarray({**(values or {}), **overrides}[k]))
            if np.unique(arr).size > 1:
                raise ParameterError(f"parameter '{k}' changes the compiled program: one value per batch")
    shapes = {np.shape(x) for x in merged.values() if np.ndim(x) > 0}
    if len(shapes) > 1:
        raise ParameterError(f"batched parameters must share one length; got shapes {sorted(shapes)}")
    n = shapes.pop()[0] if shapes else None
    fields: dict[str, Any] = {}
    for f in _SCALAR_FIELDS:
        x = np.asarray(merged[f], dtype=float)
        fields[f] = np.broadcast_to(x, (n,)).copy() if n is not None else x
    st = np.stack([np.asarray(merged[f"step{i}_time_s"], float) for i in range(N_STEPS_MAX)], axis=-1)
    sa = np.stack([np.asarray(merged[f"step{i}_n"], float) for i in range(N_STEPS_MAX)], axis=-1)
    if n is not None:
        st = np.broadcast_to(st, (n, N_STEPS_MAX)).copy()
        sa = np.broadcast_to(sa, (n, N_STEPS_MAX)).copy()
    fields["step_times_s"] = st
    fields["step_n"] = sa
    return RunParams(**fields), static


def params_to_columns(params: RunParams) -> dict[str, np.ndarray]:
    """Flatten a batch of :class:`RunParams` into one column per named parameter."""
    cols = {f: np.asarray(getattr(params, f)) for f in _SCALAR_FIELDS}
    st = np.asarray(params.step_times_s)
    sa = np.asarray(params.step_n)
    for i in range(N_STEPS_MAX):
        cols[f"step{i}_time_s"] = st[..., i]
        cols[f"step{i}_n"] = sa[..., i]
    return cols


# ----- derived quantities (computed, never stored) -------------------------------------------------

def rho_g(p: RunParams):
    """Specific weight of water rho*g [N m^-3]."""
    return p.rho * p.g


def f_vbm_limit_n(p: RunParams):
    """VBM force limit |F| <= rho*g*vbm_volume_m3 [N] (volume stops)."""
    return p.rho * p.g * p.vbm_volume_m3


def initial_depth_m(p: RunParams):
    """Z(0) = Z_ref - E0 [m]."""
    return p.z_ref_m - p.e0_m


def n_periods(horizon_s: float, ts_s: float) -> int:
    """Number of control periods covering ``horizon_s`` (rounded to the nearest period)."""
    return max(1, int(round(float(horizon_s) / float(ts_s))))
