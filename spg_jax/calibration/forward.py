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

**The same run as ``spg-jax run``.** ``setup`` runs once, in ``make_forward``, with the fitted
parameters at their start values (``tool.COF`` as FS = FD = start), and the forward drives the
one chunk function ``integrate.run_chunk`` with the problem's own model: the adaptive step (under
``stop_gradient``: the schedule is not differentiated, the physics along it is), the kernel
rebuilds and the step re-estimates after them, exactly as ``runner.run``. Its records are the
run's, step for step. What the set-up fixes stays fixed: particles, kernel capacities and
search grid, the base step, the mass-scaling added mass. For the elastic wave-speed fields
(``material.E``, ``material.nu``, ``material.density``) the set-up takes the bound that makes
the critical step smallest (E upper, density lower, nu the end with the larger P-wave modulus),
so the base step is stable over the whole parameter box. Output settings (frames, chunk_steps)
do not matter: the chunks of the forward are single kernel intervals.

**Steps past the end.** An adaptive run takes a number of steps that depends on the parameters;
the forward scans a fixed number of units, ``UNIT_MARGIN`` more than the start run needed, and a
unit that starts at the end time does nothing. Past the end the curves hold their last value
and the abscissa goes on by the last step's increment (beyond every target window, which lies
inside the run). An evaluation that needs more units, or larger kernel capacities, is NaN; the
fit then asks ``SimulatorForward.recover`` for a forward that fits (capacities regrown by the
one reallocation loop ``runner.regrow``, units doubled) and evaluates again.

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
stiffness and particle masses follow them inside the step), the tool's contact parameters
``tool.FS``, ``tool.FD``, ``tool.DC``, ``tool.alpha``, ``tool.damping``, ``tool.v_eps`` (->
``ContactParams``), the alias ``tool.COF`` (one Coulomb coefficient: sets FS = FD together; with
the default DC = 0 the friction law is mu = FS, so FD alone has no effect and FS alone is the
same as COF), the tool's ``tool.rpm`` and ``tool.feed``, the initial velocity's components
``initial.velocity.x|y|z`` and the prescribed components of each bc entry ``bc.I.velocity.x|y|z``
(-> ``MotionParams``), the penalty wall's ``wall.alpha`` and ``wall.damping`` (->
``WallParams``), and the bond-failure thresholds ``spg.FS`` and ``spg.STRETCH`` (->
``FailureParams``; a bond breaks when a threshold is crossed,
a discrete event, so their gradient is zero almost everywhere: fit them by a parameter sweep,
not by gradients; a warning says so). Fields that change shapes or the host set-up (geometry,
spacing, DX, SMSTEP, KERNEL, time, tool geometry and motion, ...) are refused with a JobError
that names the field and lists what can be fitted.

**Gradients.** The scan unit (one kernel interval of SMSTEP steps with kernel updates, else
one step) runs under its own ``jax.checkpoint`` in ``gradients.checkpointed_scan``;
``job.gradient.segment`` (in steps, 0 = sqrt rule) is rounded to whole units. Reverse mode then
stores the carry at segment starts, recomputes one segment storing one carry per unit, then one
unit storing its steps' residuals: memory ~ (n_u / s + s) carries + SMSTEP step residuals for
n_u units in segments of s (about 2 sqrt(n_u)), at the cost of about two extra primal runs.
Forward mode and plain evaluation pay nothing for the checkpoints.
"""
from __future__ import annotations

import dataclasses
import math
import warnings

import jax
import jax.numpy as jnp

from ..contact.tool import ContactParams
from ..devices import batch_devices, constrain, padded, replicate
from ..contact.wall import WallParams
from ..fields import declared
from ..integrate import end_reached, run_chunk
from ..kernel_update import NO_FAILURE_FS, FailureParams, pad_kernel
from ..materials.library import MATERIAL_CLASSES
from ..parameters import locate, material_part, scalar_names, with_values
from ..problem import initial_state, make_static, run_params, setup, time_scale
from ..runner import SimulationError, batch_model, check_status, regrow, slotless_model, with_contact_capacity
from ..scene import SECTIONS, SceneError, flatten_keys, load_scene, part_materials
from .gradients import checkpointed_scan
from .job import PARAMETER_ALIASES, Job, JobError

__all__ = ["make_forward", "make_scene_forward", "SimulatorForward", "JointForward", "fittable_fields", "forward_curves",
           "CONTACT_FIELDS", "KERNEL_FIELDS", "WALL_FIELDS", "COF_ALIAS", "ForwardCheckError"]

# the scene names of each group of run parameters (``parameters``: declared once on the pytrees)
COF_ALIAS = "tool.COF"  # one Coulomb coefficient: FS = FD
assert COF_ALIAS in PARAMETER_ALIASES  # load_job accepts it (job.PARAMETER_ALIASES)
CONTACT_FIELDS = [f"tool.{key}" for key in declared(ContactParams)] + [COF_ALIAS]
# gradient zero almost everywhere (discrete bond failure); spg.failure_band is declared there
# too but switches the graded rule on, a static setting
KERNEL_FIELDS = [f"spg.{key}" for key in declared(FailureParams) if key != "failure_band"]
WALL_FIELDS = [f"wall.{key}" for key in declared(WallParams)]  # the penalty wall (the kinematic one has none)
TOOL_MOTION_FIELDS = ["tool.rpm", "tool.feed"]  # the other motion parameters: scalar_names of the scene
MATERIAL_FIELDS_OF = {model: [f"material.{key}" for key in declared(cls)] for model, cls in MATERIAL_CLASSES.items()}
_RECORDS = {"thrust": "thrust_N", "torque": "torque_Nm"}  # curve -> record of integrate.make_step
# scan units beyond those the start run needed: other parameters may take smaller steps (an
# evaluation that needs more is repeated with more, ``SimulatorForward.recover``)
UNIT_MARGIN = 0.15
MAX_LENGTHENING = 6  # doublings of the scan units before a run short of its end time counts as collapsed


class ForwardCheckError(JobError):
    """The start run of a forward model is not usable (not finite, capacity overflow)."""


def fittable_fields(scene: dict) -> list[str]:
    """Sorted parameter names the forward can fit for a validated scene dict."""
    out = list(MATERIAL_FIELDS_OF[scene["material"]["model"]])
    out += [f"part.{i}.{n}" for i, p in enumerate(scene["part"]) if p["material"] for n in MATERIAL_FIELDS_OF[
        scene["material"]["model"]]]
    if scene["tool"]["enabled"]:
        out += CONTACT_FIELDS + TOOL_MOTION_FIELDS
    if scene["wall"]["enabled"] and scene["wall"]["method"] == "penalty":
        out += WALL_FIELDS
    out += KERNEL_FIELDS
    model = scene["material"]["model"]
    out += [n for n in scalar_names(scene) if locate(n, model)[0] == "motion" and n not in TOOL_MOTION_FIELDS]
    return sorted(out)


def forward_curves(scene: dict) -> list[str]:
    """Curve names a scene's forward gives: thrust and torque with a tool, and its probes."""
    return (["thrust", "torque"] if scene["tool"]["enabled"] else []) + [p["name"] for p in scene["probe"]]


def _p_wave_modulus(E, nu):
    return E * (1 - nu) / ((1 + nu) * (1 - 2 * nu))


def _setup_values(parameters, scene: dict) -> dict:
    """Scene overrides of the host set-up for the fitted parameters (module docstring): the
    start values, the stiffest bound for the wave-speed fields, tool.COF as FS = FD, a vector
    component as its vector with that component set (scene: the validated scene)."""
    vals = {}
    for p in parameters:
        group, _, index, _ = locate(PARAMETER_ALIASES.get(p.name, p.name), scene["material"]["model"])
        if index:  # initial.velocity.z -> initial.velocity; bc.0.velocity.z -> bc.0.velocity
            key = p.name.rpartition(".")[0]
            vec = list(vals.get(key) or (scene["bc"][index[0]]["velocity"] if len(index) == 2
                                         else scene["initial"]["velocity"]))
            vec[index[-1]] = p.start
            vals[key] = vec
        elif p.name == COF_ALIAS:
            vals["tool.FS"] = vals["tool.FD"] = p.start
        elif material_field(p.name) == "material.E":
            vals[p.name] = p.upper
        elif material_field(p.name) == "material.density":
            vals[p.name] = p.lower
        elif material_field(p.name) == "material.nu":
            vals[p.name] = max((p.lower, p.upper), key=lambda nu: _p_wave_modulus(1.0, nu))
        else:
            vals[p.name] = p.start
    return vals


def material_field(name: str) -> str:
    """material.FIELD of a name part.I.material.FIELD; other names as they are."""
    return name if material_part(name) is None else name.split(".", 2)[2]


def _check_parameters(parameters, scene: dict) -> None:
    """JobError for a parameter the forward cannot fit (naming it and listing the fittable ones)."""
    allowed = fittable_fields(scene)
    for p in parameters:
        if p.name in allowed:
            field = locate(PARAMETER_ALIASES.get(p.name, p.name), scene["material"]["model"])[3]
            if p.unit != field.unit:
                raise JobError(f"parameter {p.name!r}: unit {p.unit!r}, but the scene declares it in {field.unit!r}: "
                               f"give start, lower and upper in {field.unit!r} (or leave unit out)")
            for k, v in (("lower", p.lower), ("upper", p.upper)):
                error = field.check(v) if field.check else None
                if error:
                    raise JobError(f"parameter {p.name!r}: {k} = {v!r} is {error} declared for it ({field.unit}): "
                                   f"the fit would try values the scene refuses")
            continue
        sec, _, key = p.name.partition(".")
        if p.name in CONTACT_FIELDS or p.name in TOOL_MOTION_FIELDS:
            why = "the scene has no tool (tool.enabled = false)"
        elif sec == "bc":
            why = ("the scene's bc entries prescribe no such component (a free component is no parameter; "
                   "name a prescribed one as bc.ENTRY.velocity.x|y|z)")
        elif p.name in WALL_FIELDS:
            why = "the scene has no penalty wall (wall.enabled = false, or wall.method = 'kinematic', which has no parameters)"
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
    try:
        return load_scene(scene, overrides, preset or None)
    except SceneError as e:
        raise JobError(f"scene {scene if isinstance(scene, str) else scene.get('name')!r}: {e}") from None


def _set_up(scene, overrides: dict, preset: str, parameters, loaded: dict):
    """The host set-up for the fitted parameters; loaded: the scene as ``_load`` validated it."""
    ov = {**overrides, **_setup_values(parameters, loaded), "output.frames": 0, "output.chunk_steps": 0}
    try:
        return setup(scene, ov, preset or None)
    except SceneError as e:
        raise JobError(f"scene {scene if isinstance(scene, str) else scene.get('name')!r} with the job's "
                       f"overrides and the parameters' start values: {e}") from None


class SimulatorForward:
    """A scene's forward model (``make_forward``, ``make_scene_forward``): call it with
    {parameter name: scalar} -> {curve: (abscissa [T], values [T])}, T = n_steps.

    It drives the one chunk function ``integrate.run_chunk`` exactly as ``runner.run`` does
    (same model: adaptive steps, kernel rebuilds and step re-estimates), one scan unit at a
    time: one kernel interval (SMSTEP steps) with kernel updates, else one step, each under
    ``jax.checkpoint`` in ``gradients.checkpointed_scan``. An adaptive run takes a number of
    steps that depends on the parameters, so the forward scans a fixed number of units
    (``n_units``, sized by ``check`` with a margin) and units past the end time do nothing
    (``lax.cond``); their samples hold the last value (module docstring).

    Attributes: problem (``problem.Problem``; its capacities regrown if the start run
    overflowed them), model, parameters (``ParameterSpec``s) and names, curves, abscissa
    ("travel" | "time"), time_scale, unit_steps, n_units, n_steps = n_units x unit_steps,
    segment (scan units per checkpointed segment; None = sqrt rule). Hashable by identity."""

    def __init__(self, problem, parameters, abscissa: str, curves: tuple, segment_steps: int = 0,
                 initial_problem=None, n_units: int | None = None):
        self.problem = problem
        # the initial kernel is built at the set-up's capacities and padded to regrown ones
        self._initial_problem = problem if initial_problem is None else initial_problem
        self.model = problem.model
        self.parameters = tuple(parameters)
        self.names = tuple(p.name for p in self.parameters)
        self.curves = tuple(curves)
        self.abscissa = abscissa
        self.time_scale = time_scale(problem.scene)
        cfg = self.model.kernel
        self.unit_steps = cfg.smstep if cfg is not None and cfg.active else 1
        # a fixed-step run takes problem.n_steps steps; an adaptive one at least that many
        self.n_units = n_units or math.ceil(problem.n_steps / self.unit_steps)
        self.n_steps = self.n_units * self.unit_steps
        self.segment_steps = segment_steps
        self.segment = (None if not segment_steps
                        else max(1, min(self.n_units, round(segment_steps / self.unit_steps))))
        self._base = run_params(problem)
        self._static = make_static(problem)

    def __repr__(self):
        kind = "adaptive" if self.model.adaptive_dt else "fixed"
        return (f"SimulatorForward({self.problem.scene['name']!r}, {list(self.names)}, {self.n_steps} {kind} steps "
                f"from {self.problem.dt:.4g} s, curves {list(self.curves)} against {self.abscissa})")

    def start(self) -> dict:
        """{parameter: start value}."""
        return {p.name: p.start for p in self.parameters}

    def replaced(self, problem=None, n_units: int | None = None) -> SimulatorForward:
        """The same forward on ``problem`` (larger capacities of the same set-up) or with
        ``n_units`` scan units."""
        return SimulatorForward(self.problem if problem is None else problem, self.parameters, self.abscissa,
                                self.curves, self.segment_steps, initial_problem=self._initial_problem,
                                n_units=n_units or self.n_units)

    def params(self, theta: dict):
        """The run's ``RunParams`` at theta {name: scalar} (traced): the scene's, the fitted ones set."""
        values = {}
        for n in self.names:
            for target in (("tool.FS", "tool.FD") if n == COF_ALIAS else (n,)):
                values[target] = theta[n]
        return with_values(self._base, values, self.problem.scene["material"]["model"],
                           part_materials(self.problem.scene))

    def inputs(self, theta: dict):
        """(Static, RunParams, initial State) of the run at theta {name: scalar} (traced)."""
        params = self.params(theta)
        s0 = initial_state(self._initial_problem, params)
        old, new = self._initial_problem.model.kernel, self.problem.model.kernel
        if old != new:
            s0 = dataclasses.replace(s0, kernel=pad_kernel(s0.kernel, old, new))
        return self._static, params, s0

    def run(self, theta: dict):
        """(final State, records [n_steps] of ``integrate.make_step``) at theta: the records of
        ``runner.run``'s history, before its conversion to physical time; steps past the end
        time have a non-increasing ``time_s`` (``genuine``)."""
        return self.run_from(*self.inputs(theta))

    def run_from(self, static, params, s0):
        """``run`` from its static arrays, parameters and initial state (``inputs``); vmappable
        over all three."""
        model, unit_steps = self.model, self.unit_steps

        def advance(s):
            return run_chunk(model, static, params, s, unit_steps)

        if model.adaptive_dt:
            idle = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), jax.eval_shape(advance, s0)[1])

            def unit(s):  # past the end time a unit does nothing (its records are zeros)
                done = end_reached(s.time, static.end_time, self.problem.dtype)
                return jax.lax.cond(done, lambda c: (c, idle), advance, s)
        else:
            unit = advance
        state, rec = checkpointed_scan(jax.checkpoint(unit, prevent_cse=False), s0, self.n_units, self.segment)
        return state, jax.tree_util.tree_map(lambda r: r.reshape((self.n_steps,) + r.shape[2:]), rec)

    def batch_key(self, theta: dict):
        """What must match for two forwards to run as one vmapped batch: the static model and
        scan, and the structure and shapes of their inputs at theta."""
        shapes = jax.eval_shape(self.inputs, theta)
        return (self.model, self.n_units, self.unit_steps, self.segment, self.problem.dtype,
                jax.tree_util.tree_structure(shapes), tuple((a.shape, a.dtype) for a in jax.tree_util.tree_leaves(shapes)))

    @staticmethod
    def genuine(rec):
        """[n_steps] bool: the steps that advanced the clock (the rest lie past the end time)."""
        t = rec["time_s"]
        return t > jnp.concatenate([jnp.zeros(1, t.dtype), t[:-1]])

    def usable(self, state):
        """[] bool: the run reached the end time with no status bit set."""
        return (state.status == 0) & end_reached(state.time, self.problem.end_time, self.problem.dtype)

    def __call__(self, theta: dict) -> dict:
        return self.curves_of(*self.run(theta))

    def curves_of(self, state, rec) -> dict:
        """{curve: (abscissa [T], values [T])} of a run's final state and records (``run``)."""
        moved = self.genuine(rec)
        last = jnp.maximum(jnp.sum(moved) - 1, 0)
        t_n = jnp.concatenate([jnp.zeros(1, rec["time_s"].dtype), rec["time_s"][:-1]])  # the contact's t^n
        x = rec["tool_travel_m"] if self.abscissa == "travel" else t_n * self.time_scale
        # past the end: the abscissa goes on by the last step's increment, the values hold
        i = jnp.arange(x.shape[0])
        step = jax.lax.stop_gradient(x[last] - x[jnp.maximum(last - 1, 0)])
        x = jnp.where(moved, x, jax.lax.stop_gradient(x[last]) + (i - last) * step)
        bad = ~self.usable(state)
        out = {}
        for c in self.curves:
            y = rec[_RECORDS.get(c, c)]
            out[c] = (x, jnp.where(bad, jnp.nan, jnp.where(moved, y, y[last])))
        return out

    def _start_run(self):
        """The start values' run on the host: (final State, steps that advanced the clock)."""
        theta = {n: jnp.asarray(v, self.problem.dtype) for n, v in self.start().items()}
        state, rec = jax.jit(self.run)(theta)
        return state, int(jnp.sum(self.genuine(rec)))

    def check(self) -> SimulatorForward:
        """Run the start once on the host and return the usable forward: capacities regrown as
        ``runner.run`` does (``runner.regrow``), scan units enough for the end time plus
        ``UNIT_MARGIN``; raises ForwardCheckError when the start run stops (its named cause)."""
        return self.recover(self.start(), strict=True) or self

    def recover(self, theta: dict, strict: bool = False) -> SimulatorForward | None:
        """After an unusable evaluation at theta: the forward with the capacities or scan units
        that theta needs (None when nothing needed to change). Raises ForwardCheckError when the
        run at theta stops for another cause (an instability, a tool passing through)."""
        theta = {n: float(v) for n, v in theta.items()}
        fwd = self.replaced()

        def attempt(problem, before):
            nonlocal fwd
            fwd = fwd.replaced(problem=problem)
            for _ in range(MAX_LENGTHENING):
                state, steps = fwd._run_at(theta)
                if int(state.status) or end_reached(float(state.time), problem.end_time, problem.dtype):
                    return state, steps
                fwd = fwd.replaced(n_units=2 * fwd.n_units)  # short of the end time: more units
            raise SimulationError(f"time step collapsed: t = {float(state.time):.4g} s of {problem.end_time:.4g} s "
                                  f"after {steps} steps (the current configuration is compressed or inverted)")

        s0 = fwd.inputs({n: jnp.asarray(v) for n, v in theta.items()})[2]
        try:
            problem, _, state, steps = regrow(fwd.problem, s0, attempt)
            check_status(state, problem)
        except SimulationError as e:
            raise ForwardCheckError(f"the forward run of scene {self.problem.scene['name']!r} at "
                                    f"{ {n: f'{v:.6g}' for n, v in theta.items()} } stops: {e}") from None
        needed = math.ceil(steps / fwd.unit_steps)
        units = fwd.n_units if not self.model.adaptive_dt else max(self.n_units if not strict else 0,
                                                                    math.ceil(needed * (1 + UNIT_MARGIN)) + 1)
        if problem is self.problem and units == self.n_units:
            return None
        return fwd.replaced(problem=problem, n_units=units)

    def _run_at(self, theta: dict):
        state, rec = jax.jit(self.run)({n: jnp.asarray(v, self.problem.dtype) for n, v in theta.items()})
        return state, int(jnp.sum(self.genuine(rec)))


def make_scene_forward(scene, parameters, curves, abscissa: str = "travel", preset: str = "",
                       overrides: dict | None = None, segment_steps: int = 0, check: bool = True) -> SimulatorForward:
    """Forward model of a scene (name, .toml path or dict) for ``parameters`` (``ParameterSpec``s:
    name, start, lower, upper), ``curves`` (names of ``forward_curves``) against ``abscissa``
    ("travel" | "time"); ``segment_steps``: steps per checkpointed segment (0 = sqrt rule).
    ``check``: ``SimulatorForward.check`` the start. Raises JobError naming what is wrong."""
    overrides = dict(flatten_keys(overrides or {}))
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
    fwd = SimulatorForward(_set_up(scene, overrides, preset, parameters, sc), parameters, abscissa,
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


class JointForward:
    """The forward of a job whose targets run under several process conditions (targets with
    their own ``overrides``): one ``SimulatorForward`` per condition on the same parameters;
    conditions whose shapes and static settings match run as one vmapped batch (``batches``).
    Curves: {prefix + curve}, prefix "" for the job's own condition and "TARGET/" for a target
    with overrides (``TargetSpec.forward_curve``). devices: how many of the visible devices
    share a batch of conditions (None: all; ``devices.batch_devices``). Hashable by identity."""

    def __init__(self, forwards: dict, devices: int | None = None):
        self.devices = devices
        batch_devices(len(forwards), devices)  # a count the machine does not have is refused here
        # {prefix: SimulatorForward}; conditions of one model take the same contact slots (other
        # feeds sweep other counts: ``runner.batch_model``) and scan the same number of units (the
        # most any of them needs), so that they can batch
        slotless = lambda f: slotless_model(f.model)
        members = {}
        for f in forwards.values():
            members.setdefault(slotless(f), []).append(f.problem)
        slots = {key: batch_model(problems).contact_capacity for key, problems in members.items()}
        forwards = {p: f if f.model.contact_capacity == slots[slotless(f)]
                    else f.replaced(problem=with_contact_capacity(f.problem, slots[slotless(f)]))
                    for p, f in forwards.items()}
        units = {}
        for f in forwards.values():
            key = (f.model, f.unit_steps)
            units[key] = max(units.get(key, 0), f.n_units)
        self.forwards = {p: f if f.n_units == units[(f.model, f.unit_steps)]
                         else f.replaced(n_units=units[(f.model, f.unit_steps)]) for p, f in forwards.items()}

    def __repr__(self):
        return "JointForward(" + ", ".join(f"{p or 'job'}: {f!r}" for p, f in self.forwards.items()) + ")"

    def __call__(self, theta: dict) -> dict:
        out = {}
        for group in self.batches(theta):
            if len(group) == 1:
                runs = [group[0][1].run(theta)]
            else:  # one vmapped run of every condition in the group
                devs = batch_devices(len(group), self.devices)
                statics, params, s0s = zip(*(f.inputs(theta) for _, f in group))
                stack = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *padded(xs, devs))
                inputs = constrain((stack(statics), stack(params), stack(s0s)), devs)
                states, recs = jax.vmap(group[0][1].run_from)(*inputs)
                member = lambda tree, i: jax.tree_util.tree_map(lambda a: a[i], tree)
                runs = [(member(states, i), member(recs, i)) for i in range(len(group))]
            curves = {}
            for (prefix, f), (state, rec) in zip(group, runs):
                curves.update({prefix + c: v for c, v in f.curves_of(state, rec).items()})
            # every device (and so every process) holds every condition's curves
            out.update(curves if len(group) == 1 else replicate(curves, devs))
        return out

    def batches(self, theta: dict) -> list:
        """The conditions grouped into vmapped batches: [[(prefix, SimulatorForward), ...], ...],
        those with equal ``SimulatorForward.batch_key`` together (e.g. other rpm or feed values,
        the same particles and capacities)."""
        groups = {}
        for prefix, f in self.forwards.items():
            groups.setdefault(f.batch_key(theta), []).append((prefix, f))
        return list(groups.values())

    def recover(self, theta: dict) -> JointForward | None:
        """``SimulatorForward.recover`` of every condition: the joint forward with the ones that
        needed more capacity or scan units replaced (None when none did)."""
        new = {p: f.recover(theta) for p, f in self.forwards.items()}
        if all(f is None for f in new.values()):
            return None
        return JointForward({p: new[p] or f for p, f in self.forwards.items()}, self.devices)


def make_forward(job: Job, check: bool = True, devices: int | None = None) -> SimulatorForward | JointForward:
    """The forward model of a calibration job (module docstring): its scene, preset and
    overrides, its parameters, the curves its targets name against their abscissa kind, and
    ``job.gradient.segment``; a ``JointForward`` when targets carry process conditions of their
    own (``overrides``), its batches split over ``devices`` of the visible devices (None: all).
    ``check``: run the start once (``SimulatorForward.check``).
    Raises JobError (unfittable parameter, unknown curve, mixed abscissas, unusable start)."""
    kind = _abscissa_kind(job)
    try:
        batch_devices(len(job.targets), devices)
    except ValueError as e:
        raise JobError(str(e)) from None
    plain = [t for t in job.targets if not t.overrides]
    forwards = {}
    if plain:
        curves = sorted({c for t in plain for c in t.curves})
        forwards[""] = make_scene_forward(job.scene, job.parameters, curves, kind, job.preset, job.overrides,
                                          job.gradient.segment, check)
    for t in job.targets:
        if t.overrides:
            try:
                forwards[f"{t.name}/"] = make_scene_forward(
                    job.scene, job.parameters, sorted(t.curves), kind, job.preset, {**job.overrides, **t.overrides},
                    job.gradient.segment, check)
            except JobError as e:
                raise JobError(f"target {t.name!r} (overrides {t.overrides}): {e}") from None
    return forwards[""] if list(forwards) == [""] else JointForward(forwards, devices)
