"""The simulator's forward model for calibration jobs: ``make_forward(job) -> forward``.

``forward({parameter name: scalar θ}) -> {curve: (abscissa [T], values [T])}`` is a pure,
jit-able, differentiable JAX function in SI units (hashable: compiled gradients are cached on
it). It runs the job's scene (``job.scene``, ``job.preset``, ``job.overrides``) for the whole
set-up run, one value per time step:

* curves ``thrust`` (N) and ``torque`` (N m) of the tool (the records ``thrust_N`` and
  ``torque_Nm`` of ``integrate.make_step``), plus one curve per scene probe (its record name,
  e.g. ``base_fz_N``);
* abscissa: the tool travel (m, ``tool_travel_m``: the distance fed since t = 0, i.e. from
  ``tool.origin``, not from the first contact) when the job's targets have a length abscissa
  (``travel_mm``, ``travel [m]``, ...), the **physical** time (s) when they have a time
  abscissa (``time_ms``, ...). The kind comes from the SI unit ``load_job`` parsed from the
  target's abscissa header (``TargetSpec.units["abscissa"]``: "m" or "s"); all targets of a job
  must use the same kind. Each value is taken where the step evaluates the contact, at t^n and
  the tool pose of t^n: travel = feed x t^n exactly, and time = t^n x time.time_scale (the
  model runs sped up by time_scale; its clock is converted here). ``run``'s history.csv lists
  the same forces against t^{n+1} instead (one step, dt x time_scale of physical time, later).

**Host set-up.** ``setup`` runs once, in ``make_forward``, with the fitted parameters at their
start values (``tool.COF`` as FS = FD = start). Everything it fixes stays fixed in the forward:
particles, the kernel capacities and search grid, the time step, the number of steps, the
mass-scaling added mass. For the elastic wave-speed fields (``material.E``, ``material.nu``,
``material.density``) the set-up instead takes the bound that makes the critical step smallest
(E upper, density lower, nu the end with the larger P-wave modulus), so the fixed step is stable
over the whole parameter box; the forward at θ then equals a run set up at the stiffest corner
with θ swapped in (mass = θ_density x volume + the fixed added mass), not a fresh set-up at θ.
The output settings (frames, chunk_steps) are ignored: the run is n_steps = SMSTEP x
ceil(end_time / (time_scale dt_setup) / SMSTEP) steps of equal length (dt_setup: time.dt, or
the automatic step).

**Fixed steps.** The step is not differentiated, so the forward runs at the fixed step of the
set-up (``Model.adaptive_dt`` off, also where ``setup`` switches it on for kernel updates and
bond failure). The adaptive step shrinks under strong compression and after bond loss; where a
run needs that, the fixed step goes unstable: set a smaller ``time.dt`` in the job's overrides
(a lower ``time.safety`` would add mass-scaling mass instead of shortening the step). E.g. the
quick drilling preset at 1.19e-6 s blows up after 1.2 mm of travel, where its adaptive step
falls to 0.72 of that; ``time.dt = 8e-7`` runs 2 mm (calibration/drilling_quick_synthetic).
``make_forward`` runs the primal once at the start (``check=True``) and stops with a JobError
naming the step and a smaller time.dt when it is not finite.

**Smoothness.** The curves are piecewise smooth in the parameters with small jumps: a
particle's stabilization stiffness switches between its elastic value and the plastic tangent
when it yields or unloads (``integrate.material_update``), bonds break, neighbours enter and
leave at kernel rebuilds, and in discrete time the step of each switch is an integer function
of the parameters. The gradient is the exact derivative of the smooth pieces; the jumps are
small (measured: ~1e-8 of the mean thrust of the short drilling run of the tests, ~2e-4 of the
loss of its plate test), but difference quotients over 1e-5 .. 1e-4 of A can straddle some, so
finite-difference checks need small steps. Some configurations are chaotic (a coarse total-Lagrangian plate under a
spinning tip beyond ~0.2 mm of indentation: a 1e-13 change grows to 1e-3): there no local
derivative describes the response, and a fit should use shorter or smoother runs.

**Parameters** (``fittable_fields``): every numeric field of the scene's material model
(``material.A``, ``material.B``, ``material.n``, ``material.C``, ``material.E``, ... -> the
``JohnsonCookParams`` / ``ElasticParams`` field; the shear modulus, Lamé constant, stabilization
stiffness and particle masses follow them inside the forward, as in ``make_context``), the
tool's contact parameters ``tool.FS``, ``tool.FD``, ``tool.DC``, ``tool.alpha``,
``tool.damping``, ``tool.v_eps`` (-> ``ContactParams``), the alias ``tool.COF`` (one Coulomb
coefficient: sets FS = FD together; with the default DC = 0 the friction law is mu = FS, so FD
alone has no effect and FS alone is the same as COF), and the bond-failure thresholds
``spg.FS`` and ``spg.STRETCH`` (-> ``KernelParams``; a bond breaks when a threshold is crossed,
a discrete event, so their gradient is zero almost everywhere: fit them by a parameter sweep,
not by gradients; a warning says so). Fields that change shapes or the host set-up (geometry,
spacing, DX, SMSTEP, KERNEL, time, tool geometry and motion, ...) are refused with a JobError
that names the field and lists what can be fitted.

**Gradients.** The steps are scanned by ``gradients.checkpointed_scan``. With kernel updates the
scan unit is one kernel interval (SMSTEP steps, then ``update_kernel``, as ``run_chunk``), under
its own ``jax.checkpoint``; ``job.gradient.segment`` (in steps, 0 = sqrt rule) is rounded to
whole intervals. Reverse mode then stores the carry at segment starts, recomputes one segment
storing one carry per interval, then one interval storing its SMSTEP steps' residuals: memory
~ (n_u / s + s) carries + SMSTEP step residuals for n_u intervals in segments of s (about
2 sqrt(n_u)), at the cost of about two extra primal runs. Forward mode and plain evaluation pay
nothing for the checkpoints.

**Capacity overflow.** The kernel is rebuilt inside the scan with capacities fixed on the host;
``run`` regrows them after an overflow, the forward cannot. ``make_forward`` (``check=True``)
runs the start once and, as ``run`` does, enlarges the overflowing capacities (and the search
grid) until nothing overflows (at most 4 times); should another θ overflow during a fit, its
curves are NaN (the fit then stops as failed instead of using a truncated kernel).
"""
from __future__ import annotations

import dataclasses
import math
import warnings

import jax
import jax.numpy as jnp

from ..integrate import ERROR_QUANTITY, make_step, update_kernel
from ..kernel import NO_FAILURE_FS
from ..scene import SECTIONS, SceneError, _flatten
from .gradients import checkpointed_scan
from .job import PARAMETER_ALIASES, Job, JobError

__all__ = ["make_forward", "make_scene_forward", "SimulatorForward", "fittable_fields", "forward_curves",
           "CONTACT_FIELDS", "KERNEL_FIELDS", "COF_ALIAS", "ForwardCheckError"]

# scene field -> ContactParams fields it sets
CONTACT_FIELDS = {
    "tool.FS": ("fs",), "tool.FD": ("fd",), "tool.DC": ("dc",), "tool.alpha": ("alpha",),
    "tool.damping": ("damping",), "tool.v_eps": ("v_eps",), "tool.COF": ("fs", "fd"),
}
COF_ALIAS = "tool.COF"
assert COF_ALIAS in PARAMETER_ALIASES  # load_job accepts it (job.PARAMETER_ALIASES)
# scene field -> KernelParams field (gradient zero almost everywhere: discrete bond failure)
KERNEL_FIELDS = {"spg.FS": "fs", "spg.STRETCH": "stretch"}
_RECORDS = {"thrust": "thrust_N", "torque": "torque_Nm"}  # curve -> record of integrate.make_step
MAX_REGROW = 4


class ForwardCheckError(JobError):
    """The start run of a forward model is not usable (not finite, capacity overflow)."""


def fittable_fields(scene: dict) -> list[str]:
    """Sorted parameter names the forward can fit for a validated scene dict."""
    from ..simulate import MATERIAL_FIELDS

    out = [f"material.{k}" for k in MATERIAL_FIELDS[scene["material"]["model"]]]
    if scene["tool"]["enabled"]:
        out += list(CONTACT_FIELDS)
    out += list(KERNEL_FIELDS)
    return sorted(out)


def forward_curves(scene: dict) -> list[str]:
    """Curve names a scene's forward gives: thrust and torque with a tool, and its probes."""
    return (["thrust", "torque"] if scene["tool"]["enabled"] else []) + [p["name"] for p in scene["probe"]]


def _p_wave_modulus(E, nu):
    return E * (1 - nu) / ((1 + nu) * (1 - 2 * nu))


def _setup_values(parameters) -> dict:
    """Scene overrides of the host set-up for the fitted parameters (module docstring): the
    start values, the stiffest bound for the wave-speed fields, tool.COF as FS = FD."""
    vals = {}
    for p in parameters:
        if p.name == COF_ALIAS:
            vals["tool.FS"] = vals["tool.FD"] = p.start
        elif p.name == "material.E":
            vals[p.name] = p.upper
        elif p.name == "material.density":
            vals[p.name] = p.lower
        elif p.name == "material.nu":
            vals[p.name] = max((p.lower, p.upper), key=lambda nu: _p_wave_modulus(1.0, nu))
        else:
            vals[p.name] = p.start
    return vals


def _check_parameters(parameters, scene: dict) -> None:
    """JobError for a parameter the forward cannot fit (naming it and listing the fittable ones)."""
    allowed = fittable_fields(scene)
    for p in parameters:
        if p.name in allowed:
            continue
        sec, _, key = p.name.partition(".")
        if p.name in CONTACT_FIELDS:
            why = "the scene has no tool (tool.enabled = false)"
        elif sec == "material" and key in SECTIONS["material"]:
            why = ("it is a switch or a name, not a number" if key in ("heating", "return_mapping", "model", "library")
                   else f"it is no parameter of material.model = {scene['material']['model']!r}")
        else:
            why = ("it changes shapes or the host set-up (particles, kernel lists and supports, time step, "
                   "number of steps, tool geometry or motion), which stay fixed in the differentiated run")
        raise JobError(f"parameter {p.name!r} cannot be fitted by the simulator's forward model: {why}; "
                       f"fittable fields for this scene: {allowed}")
    kern = [p for p in parameters if p.name in KERNEL_FIELDS]
    if kern:
        fs = next((p for p in parameters if p.name == "spg.FS"), None)
        if fs is not None and fs.upper >= NO_FAILURE_FS:
            raise JobError(f"parameter 'spg.FS': upper = {fs.upper:g} reaches {NO_FAILURE_FS:g}, which means no "
                           f"bond failure (another kernel set-up); keep the bounds below {NO_FAILURE_FS:g}")
        if fs is None and scene["spg"]["FS"] >= NO_FAILURE_FS:
            raise JobError(f"parameter 'spg.STRETCH': the scene has no bond failure (spg.FS = "
                           f"{scene['spg']['FS']:g} >= {NO_FAILURE_FS:g}); set spg.FS in the job's overrides")
        names = [p.name for p in kern]
        warnings.warn(f"{names}: a bond breaks when its threshold is crossed (a discrete event), so the gradient "
                      f"with respect to {names} is zero almost everywhere; fit them by a sweep, not by gradients",
                      stacklevel=3)


def _load(scene, overrides: dict, preset: str):
    from ..scene import load_scene

    try:
        return load_scene(scene, overrides, preset or None)
    except SceneError as e:
        raise JobError(f"scene {scene if isinstance(scene, str) else scene.get('name')!r}: {e}") from None


def _set_up(scene, overrides: dict, preset: str, parameters):
    from ..simulate import setup

    ov = {**overrides, **_setup_values(parameters), "output.frames": 0, "output.chunk_steps": 0}
    try:
        return setup(scene, ov, preset or None)
    except SceneError as e:
        raise JobError(f"scene {scene if isinstance(scene, str) else scene.get('name')!r} with the job's "
                       f"overrides and the parameters' start values: {e}") from None


class SimulatorForward:
    """A scene's forward model (``make_forward``, ``make_scene_forward``): call it with
    {parameter name: scalar} -> {curve: (abscissa [T], values [T])}, T = n_steps.

    Attributes: problem (``simulate.Problem`` set up on the host; its kernel capacities regrown
    if the start run overflowed them), model (its Model, fixed steps), parameters
    (``ParameterSpec``s) and names, curves, abscissa ("travel" | "time"), n_steps, dt (model s),
    time_scale, unit_steps (steps per scan unit: SMSTEP with kernel updates, else 1), n_units,
    segment (scan units per checkpointed segment; None = sqrt rule). Hashable by identity."""

    def __init__(self, problem, parameters, abscissa: str, curves: tuple, segment_steps: int = 0,
                 initial_problem=None):
        from ..simulate import initial_velocity, material_params, time_scale

        self.problem = problem
        # the initial kernel is built at the set-up's capacities and padded to regrown ones
        self._initial_problem = problem if initial_problem is None else initial_problem
        self.model = dataclasses.replace(problem.model, adaptive_dt=False)
        self.parameters = tuple(parameters)
        self.names = tuple(p.name for p in self.parameters)
        self.curves = tuple(curves)
        self.abscissa = abscissa
        self.time_scale = time_scale(problem.scene)
        cfg = self.model.kernel
        self.unit_steps = cfg.smstep if cfg is not None and cfg.active else 1
        # whole kernel intervals of equal steps that land on the end time
        self.n_units = math.ceil(math.ceil(problem.end_time / problem.dt * (1 - 1e-12)) / self.unit_steps)
        self.n_steps = self.n_units * self.unit_steps
        self.dt = problem.end_time / self.n_steps
        self.segment_steps = segment_steps
        self.segment = (None if not segment_steps
                        else max(1, min(self.n_units, round(segment_steps / self.unit_steps))))
        self._base = material_params(problem.scene, problem.dtype)
        self._v0 = initial_velocity(problem)

    def __repr__(self):
        return (f"SimulatorForward({self.problem.scene['name']!r}, {list(self.names)}, {self.n_steps} fixed steps "
                f"of {self.dt:.4g} s, curves {list(self.curves)} against {self.abscissa})")

    def start(self) -> dict:
        """{parameter: start value}."""
        return {p.name: p.start for p in self.parameters}

    def regrown(self, problem) -> SimulatorForward:
        """The same forward on ``problem`` (larger kernel capacities of the same set-up)."""
        return SimulatorForward(problem, self.parameters, self.abscissa, self.curves, self.segment_steps,
                                initial_problem=self._initial_problem)

    def contexts(self, theta: dict):
        """(StepContext, initial State) at parameters theta {name: scalar} (traced)."""
        from ..kernel import pad_kernel
        from ..simulate import initial_state, make_context

        d = self.problem.dtype
        cast = lambda v: jnp.asarray(v, d)
        mat = dataclasses.replace(self._base, **{n.split(".", 1)[1]: cast(theta[n]) for n in self.names
                                                 if n.startswith("material.")})
        ctx = make_context(self.problem, mat, dt=self.dt)  # masses and stabilization stiffness follow mat
        tool = {f: cast(theta[n]) for n in self.names if n in CONTACT_FIELDS for f in CONTACT_FIELDS[n]}
        if tool:
            ctx = dataclasses.replace(ctx, tool_params=dataclasses.replace(ctx.tool_params, **tool))
        kern = {KERNEL_FIELDS[n]: cast(theta[n]) for n in self.names if n in KERNEL_FIELDS}
        if kern:
            ctx = dataclasses.replace(ctx, kernel_params=dataclasses.replace(ctx.kernel_params, **kern))
        s0 = initial_state(self._initial_problem, mat, self._v0)
        old, new = self._initial_problem.model.kernel, self.problem.model.kernel
        if old != new:
            s0 = dataclasses.replace(s0, kernel=pad_kernel(s0.kernel, old, new))
        return ctx, s0

    def run(self, theta: dict):
        """(final State, {"t_n", "tool_travel_m" (with a tool), the record of each curve: [n_steps]})
        at theta; t_n: model time (s) at which each step evaluates the contact; with kernel
        updates also "kernel_overflow" (the overflow bits after each step's interval)."""
        model = self.model
        ctx, s0 = self.contexts(theta)
        step = make_step(model)
        names = [_RECORDS.get(c, c) for c in self.curves] + (["tool_travel_m"] if model.tool else [])

        def one(s):
            t_n = s.time
            s, rec = step(ctx, s)
            return s, {"t_n": t_n.astype(jnp.float64), **{k: rec[k] for k in names}}

        if self.unit_steps > 1:  # a kernel interval, as run_chunk, under its own checkpoint
            def interval(s):
                s, rec = jax.lax.scan(lambda c, _: one(c), s, None, length=self.unit_steps)
                s = update_kernel(model, ctx, s)
                return s, (rec, s.kernel.overflow)

            state, (rec, overflow) = checkpointed_scan(jax.checkpoint(interval, prevent_cse=False), s0,
                                                       self.n_units, self.segment)
            rec = jax.tree_util.tree_map(lambda r: r.reshape((self.n_steps,)), rec)
            rec["kernel_overflow"] = jnp.repeat(overflow, self.unit_steps)
            return state, rec
        return checkpointed_scan(one, s0, self.n_steps, self.segment)

    @staticmethod
    def flags(state):
        """(error code, kernel overflow bits) of a final state: both 0 when the run is usable."""
        overflow = state.kernel.overflow if state.kernel is not None else jnp.zeros((), jnp.int32)
        return state.error, overflow

    def __call__(self, theta: dict) -> dict:
        state, rec = self.run(theta)
        error, overflow = self.flags(state)
        bad = (error != 0) | (overflow != 0)
        x = rec["tool_travel_m"] if self.abscissa == "travel" else rec["t_n"] * self.time_scale
        return {c: (x, jnp.where(bad, jnp.nan, rec[_RECORDS.get(c, c)])) for c in self.curves}

    def check(self) -> SimulatorForward:
        """Run the start once on the host: raises ForwardCheckError when it is not finite;
        regrows overflowing kernel capacities as ``run`` does. Returns the usable forward."""
        from ..simulate import _grow_kernel  # the reallocation rule of run()

        fwd = self
        for attempt in range(MAX_REGROW + 1):
            theta = {n: jnp.asarray(v, fwd.problem.dtype) for n, v in fwd.start().items()}

            def probe(t, fwd=fwd):
                state, rec = fwd.run(t)
                ovf = rec.get("kernel_overflow", jnp.zeros(fwd.n_steps, jnp.int32))
                first = jnp.where(jnp.any(ovf != 0), jnp.argmax(ovf != 0), fwd.n_steps)
                return state.error, state.error_step, state.kernel.overflow if state.kernel is not None else 0, \
                    first, state.x, fwd.contexts(t)[1]

            error, error_step, overflow, first_overflow, x_end, s0 = jax.jit(probe)(theta)
            error, error_step, overflow, first_overflow = (int(v) for v in (error, error_step, overflow,
                                                                              first_overflow))
            # an unstable run overflows the search grid too: an error before the first overflow
            # (or in its interval) is the instability, an overflow first gets larger capacities
            if error and error_step < first_overflow + fwd.unit_steps:
                raise ForwardCheckError(
                    f"the forward run of scene {fwd.problem.scene['name']!r} at the start values is not finite "
                    f"(non-finite {ERROR_QUANTITY.get(error, error)} at step {error_step} of {fwd.n_steps} fixed "
                    f"steps of {fwd.dt:.4g} s): the fixed step is unstable; set a smaller time.dt in the job's "
                    f"overrides (e.g. {0.7 * fwd.dt:.3g} s, or the dt_min_s of an adaptive spg-jax run)")
            if not overflow:
                return fwd
            if attempt == MAX_REGROW:
                break
            grown, _ = _grow_kernel(fwd.problem, overflow, s0, dataclasses.replace(s0, x=x_end))
            fwd = fwd.regrown(grown)
        raise ForwardCheckError(f"kernel capacities still overflow at the start values (flags {overflow}) after "
                                f"{MAX_REGROW} reallocations: raise spg.capacity_headroom in the job's overrides")


def make_scene_forward(scene, parameters, curves, abscissa: str = "travel", preset: str = "",
                       overrides: dict | None = None, segment_steps: int = 0, check: bool = True) -> SimulatorForward:
    """Forward model of a scene (name, .toml path or dict) for ``parameters`` (``ParameterSpec``s:
    name, start, lower, upper), ``curves`` (names of ``forward_curves``) against ``abscissa``
    ("travel" | "time"); ``segment_steps``: steps per checkpointed segment (0 = sqrt rule).
    ``check``: ``SimulatorForward.check`` the start. Raises JobError naming what is wrong."""
    overrides = dict(_flatten(overrides or {}))
    parameters = tuple(parameters)
    sc = _load(scene, overrides, preset)
    _check_parameters(parameters, sc)
    available = forward_curves(sc)
    bad = [c for c in curves if c not in available]
    if bad:
        raise JobError(f"curve {bad[0]!r} is not a forward curve of scene {sc['name']!r}; available: {available}")
    if abscissa not in ("travel", "time"):
        raise JobError(f"abscissa {abscissa!r} is not one of ['travel', 'time']")
    if abscissa == "travel" and not sc["tool"]["enabled"]:
        raise JobError(f"scene {sc['name']!r} has no tool, so no tool travel: give the targets a time abscissa")
    fwd = SimulatorForward(_set_up(scene, overrides, preset, parameters), parameters, abscissa,
                           tuple(sorted(set(curves))), segment_steps)
    return fwd.check() if check else fwd


def _abscissa_kind(job: Job) -> str:
    units = sorted({t.units["abscissa"] for t in job.targets})
    if len(units) > 1:
        raise JobError(f"the targets' abscissas are in {units}: the forward's curves have one abscissa, tool travel "
                       f"(m) or time (s); give every target the same kind")
    kind = {"m": "travel", "s": "time"}.get(units[0])
    if kind is None:
        raise JobError(f"target abscissa unit {units[0]!r}: the forward gives curves against tool travel (a length "
                       f"column, e.g. travel_mm) or time (e.g. time_ms)")
    return kind


def make_forward(job: Job, check: bool = True) -> SimulatorForward:
    """The forward model of a calibration job (module docstring): its scene, preset and
    overrides, its parameters, the curves its targets name against their abscissa kind, and
    ``job.gradient.segment``. ``check``: run the start once (``SimulatorForward.check``).
    Raises JobError (unfittable parameter, unknown curve, mixed abscissas, unusable start)."""
    curves = sorted({c for t in job.targets for c in t.curves})
    return make_scene_forward(job.scene, job.parameters, curves, _abscissa_kind(job), job.preset, job.overrides,
                              job.gradient.segment, check)
