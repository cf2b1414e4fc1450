"""Scenario configuration: the validated structure of a scenario file.

Every struct forbids unknown fields, so a misspelt key is an error rather than a silently ignored setting.
Field-level ranges are declared with ``msgspec.Meta`` and checked while decoding; relations between fields
(T0 < T, whole numbers of ticks, the slave mass inside the design range) are checked by
:func:`semantic_errors` after decoding, so that each error can name the key it is about; it also rejects
every NaN or infinite number anywhere in the scenario (:func:`non_finite_errors`), so that a plain
``float`` field needs no bounds of its own to be safe. Checks inside one table are made in
``__post_init__``, whose messages start with ``field:`` for the same reason.
"""

from __future__ import annotations

import itertools
import math
import sys
from typing import Annotated, Literal

import msgspec
from msgspec import Meta, field

# Bounded by the largest float so that infinity (and 1.8e308, which TOML reads as infinity) is an error.
Positive = Annotated[float, Meta(gt=0.0, le=sys.float_info.max)]
NonNegative = Annotated[float, Meta(ge=0.0, le=sys.float_info.max)]
Probability = Annotated[float, Meta(ge=0.0, le=1.0)]

#: The longest time a scenario may name, in seconds (about 31.7 years). The link model and the stations
#: turn times into integer nanoseconds, through floats: under this bound even the sum of two times (an
#: outage's start_s + duration_s) is 2e18 ns, finite as a float and inside a signed 64-bit integer
#: (9.2e18 ns), where 1e308 s would overflow to infinity.
MAX_TIME_S = 1e9
Seconds = Annotated[float, Meta(ge=0.0, le=MAX_TIME_S)]
PositiveSeconds = Annotated[float, Meta(gt=0.0, le=MAX_TIME_S)]
Milliseconds = Annotated[float, Meta(ge=0.0, le=MAX_TIME_S * 1e3)]
PositiveMilliseconds = Annotated[float, Meta(gt=0.0, le=MAX_TIME_S * 1e3)]

#: Relative tolerance when checking that a duration is a whole number of ticks: generous enough for
#: decimal literals such as 0.005 s at 1 kHz, far tighter than any real misconfiguration.
TICK_MULTIPLE_TOLERANCE = 1e-9

#: The most walls one environment may hold: each wall doubles the number of precomputed contact modes.
MAX_WALLS = 4


class _Section(msgspec.Struct, forbid_unknown_fields=True, frozen=True, kw_only=True):
    """Base of every configuration table: unknown keys are errors, values are immutable."""


class Timing(_Section):
    """Tick rate of both stations."""

    rate_hz: Positive = 1000.0


class Plant(_Section):
    """The two 1-DOF rigid robots, with the friction and weight of each joint.

    Each joint's friction is Coulomb's (a force of constant size against the motion), stiction (the
    largest force a joint at rest holds; by default equal to the Coulomb friction, and never below it)
    and viscous (proportional to the velocity); its weight is a constant force along the axis, towards
    negative positions when positive. Every default is zero: frictionless, weightless robots.
    """

    master_mass_kg: Positive = 1.0
    slave_mass_kg: Positive = 1.0
    slave_force_limit_N: Positive | None = None
    master_coulomb_friction_N: NonNegative = 0.0
    master_static_friction_N: NonNegative | None = None
    master_viscous_friction_Ns_per_m: NonNegative = 0.0
    master_gravity_N: float = 0.0
    slave_coulomb_friction_N: NonNegative = 0.0
    slave_static_friction_N: NonNegative | None = None
    slave_viscous_friction_Ns_per_m: NonNegative = 0.0
    slave_gravity_N: float = 0.0

    def __post_init__(self) -> None:
        for joint in ("master", "slave"):
            coulomb = getattr(self, f"{joint}_coulomb_friction_N")
            static = getattr(self, f"{joint}_static_friction_N")
            if static is not None and static < coulomb:
                raise ValueError(
                    f"{joint}_static_friction_N: {static!r} N is below {joint}_coulomb_friction_N = "
                    f"{coulomb!r} N: a joint at rest holds at least the friction it slides with (leave "
                    "the key out for stiction equal to the Coulomb friction)")


#: The friction and weight keys of each joint in ``[plant]``, after the ``master_`` or ``slave_`` prefix.
FRICTION_KEYS = ("coulomb_friction_N", "static_friction_N", "viscous_friction_Ns_per_m", "gravity_N")


#: The slave's control methods (:mod:`common.controller`): the paper's switching controller; ours, whose
#: phase 1 holds the slave at the master's velocity instead of stopping it (the velocity held over the
#: phase, or each tick's sample); a disturbance observer; a force sensor; and the friction-compensated
#: variants of the switching controller and of the disturbance observer (:mod:`common.friction_compensation`).
Method = Literal["switching", "cruise", "cruise_tick", "dob", "force_sensor", "switching_fc", "dob_fc",
                 "switching_fit"]
#: The methods with the paper's two phases, for which ``feedback`` chooses what the master is shown.
SWITCHING_METHODS = ("switching", "cruise", "cruise_tick", "switching_fc", "switching_fit")
#: The methods that fit a sampled drive's samples, and so need one.
SAMPLED_METHODS = ("switching_fit",)


class Controller(_Section):
    """The slave's controller: the method, and its gains.

    The switching methods (``switching``, ``cruise``, ``cruise_tick``) use the period T, the estimation
    phase T0, K0, the phase-2 PD gains K1 and K2, and ``feedback``; ``cruise`` also ``cruise_correction``,
    the share of the position error that the velocity it sets in phase 1 closes over a period (0 to 2).
    ``dob`` and ``force_sensor`` track with a PD that is always on, of stiffness K1 and damping
    ``tracking_K2`` (default :attr:`tracking_damping_Ns_per_m`);
    ``dob`` estimates with ``dob_nominal_mass_kg`` and ``dob_cutoff_rad_s``, ``force_sensor`` measures with
    ``sensor_noise_N`` and ``sensor_cutoff_rad_s``. The friction-compensated variants (``switching_fc``,
    ``dob_fc``) take the slave joint's nominal friction and weight from ``friction_model_coulomb_N``,
    ``friction_model_viscous_Ns_per_m`` and ``friction_model_gravity_N`` (as ``teleop-scenario identify``
    writes them), and ``switching_fc`` probes in phase 1 at ``friction_probe_velocity_m_per_s``.
    ``switching_fit`` (a sampled drive only) is the switching controller whose memory takes the force fitted
    to phase 1's encoder samples (:mod:`common.phase_fit`) instead of ``K0 v_S``. A key
    that the configured method does not use is ignored.
    """

    method: Method = "switching"
    period_s: PositiveSeconds = 0.01
    estimation_s: PositiveSeconds = 0.005
    K0: Positive = 1e5
    K1: Positive = 200.0
    K2: NonNegative = 1.0
    feedback: Literal["held", "continuous"] = "held"
    mass_range_kg: tuple[Positive, Positive] = (0.1, 10.0)
    tracking_K2: NonNegative | None = None
    cruise_correction: Annotated[float, Meta(ge=0.0, le=2.0)] = 1.0
    dob_nominal_mass_kg: Positive = 1.0
    dob_cutoff_rad_s: Positive = 500.0
    sensor_noise_N: NonNegative = 0.0
    sensor_cutoff_rad_s: Positive | None = None
    friction_model_coulomb_N: NonNegative = 0.0
    friction_model_viscous_Ns_per_m: NonNegative = 0.0
    friction_model_gravity_N: float = 0.0
    friction_probe_velocity_m_per_s: Annotated[float, Meta(gt=0.0, le=1.0)] = 1e-3

    def __post_init__(self) -> None:
        if self.mass_range_kg[0] > self.mass_range_kg[1]:
            raise ValueError("mass_range_kg: must be [low, high] with low <= high")

    @property
    def tracking_damping_Ns_per_m(self) -> float:
        """The damping of the always-on PD of ``dob`` and ``force_sensor``.

        Returns
        -------
        float
            ``tracking_K2`` when set; else critical damping ``2 sqrt(K1 m_c)`` for the geometric centre
            ``m_c = sqrt(low high)`` of ``mass_range_kg``: the load is unknown within the range, so the PD
            is designed for its middle (1 kg for the paper's 0.1 ... 10 kg).
        """
        if self.tracking_K2 is not None:
            return self.tracking_K2
        low, high = self.mass_range_kg
        return 2.0 * math.sqrt(self.K1 * math.sqrt(low * high))


class StepReference(_Section, tag_field="kind", tag="step"):
    """x_ref jumps from ``initial_m`` to ``final_m`` at ``at_s``."""

    initial_m: float = 0.0
    final_m: float = 0.25
    at_s: Seconds = 0.0


class RampReference(_Section, tag_field="kind", tag="ramp"):
    """x_ref moves linearly from ``initial_m`` to ``final_m`` during [start_s, start_s + duration_s]."""

    initial_m: float = 0.0
    final_m: float = 0.25
    start_s: Seconds = 0.0
    duration_s: PositiveSeconds = 1.0


class SineReference(_Section, tag_field="kind", tag="sine"):
    """x_ref = offset_m + amplitude_m sin(2 pi frequency_hz t + phase_rad).

    ``frequency_hz`` must be below the Nyquist rate ``timing.rate_hz / 2`` (see :func:`semantic_errors`).
    """

    amplitude_m: float = 0.1
    frequency_hz: Positive = 0.5
    offset_m: float = 0.0
    phase_rad: float = 0.0


class WaypointsReference(_Section, tag_field="kind", tag="waypoints"):
    """x_ref passes through ``points`` = [[time_s, position_m], ...], joined by minimum-jerk segments.

    Before the first point x_ref is the first position; after the last, the last position.
    """

    points: list[tuple[Seconds, float]]

    def __post_init__(self) -> None:
        if not self.points:
            raise ValueError("points: must hold at least one [time_s, position_m] pair")
        times = [p[0] for p in self.points]
        if any(b <= a for a, b in itertools.pairwise(times)):
            raise ValueError("points: waypoint times must be strictly increasing")


Reference = StepReference | RampReference | SineReference | WaypointsReference


class Operator(_Section):
    """The emulated human: F_H = sat(H(s) (x_ref - x_M)), H(s) = Kd (Td s + 1) / (T_PL s + 1)."""

    gain_N_per_m: Positive = 500.0
    lead_s: NonNegative = 1.0
    lag_s: Positive = 0.1
    force_limit_N: Positive = 100.0
    reference: Reference = field(default_factory=StepReference)


class NoForce(_Section, tag_field="kind", tag="none"):
    """No environmental force."""


class ConstantForce(_Section, tag_field="kind", tag="constant"):
    """F_E = force_N at all times."""

    force_N: float = 1.0


class StepForce(_Section, tag_field="kind", tag="step"):
    """F_E jumps from ``initial_N`` to ``force_N`` at ``at_s``."""

    force_N: float = 1.0
    at_s: Seconds = 0.0
    initial_N: float = 0.0


class SineForce(_Section, tag_field="kind", tag="sine"):
    """F_E = offset_N + amplitude_N sin(2 pi frequency_hz t + phase_rad).

    ``frequency_hz`` must be below the Nyquist rate ``timing.rate_hz / 2`` (see :func:`semantic_errors`).
    """

    amplitude_N: float = 0.5
    frequency_hz: Positive = 1.0
    offset_N: float = 0.0
    phase_rad: float = 0.0


class Wall(_Section, tag_field="kind", tag="wall"):
    """A one-sided spring-damper occupying x >= position_m (side "above") or x <= position_m ("below").

    In contact the wall pushes with -k (x - position_m) - c v, and never pulls: when that force would
    point into the wall (fast retraction) the contact is released.
    """

    position_m: float = 0.2
    stiffness_N_per_m: Positive = 1000.0
    damping_Ns_per_m: NonNegative = 0.0
    side: Literal["above", "below"] = "above"


EnvironmentTerm = NoForce | ConstantForce | StepForce | SineForce | Wall


class SumForce(_Section, tag_field="kind", tag="sum"):
    """F_E is the sum of ``terms`` (any kinds except ``sum``)."""

    terms: list[EnvironmentTerm]


Environment = EnvironmentTerm | SumForce


JitterDistribution = Literal["uniform", "normal", "pareto"]
ReorderGap = Annotated[int, Meta(ge=1)]


class GilbertElliott(_Section):
    """Gilbert-Elliott burst loss, netem's ``loss gemodel p r 1-h 1-k``, stepped once per message.

    A two-state Markov chain that starts in the good state. A message is lost with probability ``1 - k``
    when the chain is in the good state and ``1 - h`` when it is in the bad state; after each message the
    chain moves good -> bad with probability ``p`` and bad -> good with probability ``r``. With the
    defaults h = 0 and k = 1 the bad state loses everything and the good state nothing: losses come in
    bursts of mean length 1 / r, at a long-run rate p / (p + r). ``r`` defaults to 1 - p, which (as in
    netem) makes the losses independent with probability p. p = 0 turns the model off.
    """

    p: Probability
    r: Probability | None = None
    h: Probability = 0.0
    k: Probability = 1.0

    @property
    def recovery(self) -> float:
        """P(bad -> good): ``r``, or 1 - p when it is not given."""
        return 1.0 - self.p if self.r is None else self.r


class LinkChange(_Section):
    """One ``schedule`` entry: from ``at_s`` on, the keys it names take these values.

    Keys left out keep the value in force just before ``at_s`` (the table's own, or an earlier entry's).
    """

    at_s: Seconds
    delay_ms: Milliseconds | None = None
    jitter_ms: Milliseconds | None = None
    jitter_distribution: JitterDistribution | None = None
    keep_order: bool | None = None
    loss: Probability | None = None
    gilbert_elliott: GilbertElliott | None = None
    duplicate: Probability | None = None
    reorder: Probability | None = None
    reorder_gap: ReorderGap | None = None


class LinkDirection(_Section):
    """Impairment of one direction of the link; names and meanings follow Linux netem where they overlap.

    A message's fate is decided when it is sent; times count from the start of the run.

    - ``delay_ms``: fixed one-way delay.
    - ``jitter_ms`` and ``jitter_distribution``: a term added to the delay, drawn independently for each
      message. ``uniform`` (netem's default): uniform on [-jitter_ms, jitter_ms). ``normal``: jitter_ms
      times a standard normal. ``pareto``: netem's table, jitter_ms (4/3) (X - 3/2) with X Pareto of shape
      3 and minimum 1, so mean 0, standard deviation (2/sqrt 3) jitter_ms, bounded below by -(2/3)
      jitter_ms and heavy-tailed above. A latency that would be negative is zero. netem's 16-bit tables
      also cut draws off near 4 jitter_ms; these are not cut off. netem's correlations are not modelled.
    - ``keep_order``: true (the default) makes the link a FIFO: a message that its jitter would let
      overtake an earlier one is held until that one is delivered, so latencies can exceed delay + jitter
      when the jitter is larger than the gap between messages. False lets jitter reorder messages, as
      netem's own queue does. Messages picked by ``reorder`` overtake either way.
    - ``loss``: probability that a message is lost, independently of every other (netem ``loss random``).
    - ``gilbert_elliott``: burst loss (see :class:`GilbertElliott`); a message is lost if either model
      loses it.
    - ``duplicate``: probability that a message is sent twice. As netem's clone, the copy goes through
      loss, burst loss, delay, jitter and reordering on its own.
    - ``reorder`` and ``reorder_gap``: netem's ``reorder P gap N``. Once N - 1 messages have been delayed
      normally since the last reordered one, each message is, with probability ``reorder``, delivered at
      once (no delay, no jitter), ahead of the delayed ones. With the default gap of 1 every message is
      reordered independently with probability ``reorder``. As in netem this needs delay_ms > 0.
    - ``outages``: ``[[start_s, duration_s], ...]``: every message sent in [start_s, start_s + duration_s)
      is dropped; messages already in flight when an outage starts are still delivered.
    - ``schedule``: ``[{at_s = ..., delay_ms = ..., ...}, ...]`` (:class:`LinkChange`), in increasing at_s:
      the parameters change during the run. A Gilbert-Elliott chain keeps its state across changes, but
      is back in the good state once a message has been sent with the model off (no table, or p = 0).
    """

    delay_ms: Milliseconds = 0.0
    jitter_ms: Milliseconds = 0.0
    jitter_distribution: JitterDistribution = "uniform"
    keep_order: bool = True
    loss: Probability = 0.0
    gilbert_elliott: GilbertElliott | None = None
    duplicate: Probability = 0.0
    reorder: Probability = 0.0
    reorder_gap: ReorderGap = 1
    outages: list[tuple[Seconds, PositiveSeconds]] = field(default_factory=list)
    schedule: list[LinkChange] = field(default_factory=list)

    def __post_init__(self) -> None:
        # Compared in whole ns, as the link model does, so that [0.1, 0.2] and [0.3, ...] only touch.
        if any(round(b[0] * 1e9) < round((a[0] + a[1]) * 1e9) for a, b in itertools.pairwise(self.outages)):
            raise ValueError("outages: windows must be in increasing start_s order and must not overlap")
        if any(b.at_s <= a.at_s for a, b in itertools.pairwise(self.schedule)):
            raise ValueError("schedule: entries must be in strictly increasing at_s order")

    def in_force(self) -> list[tuple[float, LinkDirection]]:
        """The parameters in force over the run, one set per schedule entry.

        Returns
        -------
        list of (float, LinkDirection)
            ``(from_s, parameters)`` pairs in time order, the first from 0 s; each ``parameters`` has the
            same outages and an empty schedule.
        """
        current = msgspec.structs.replace(self, schedule=[])
        phases = [(0.0, current)]
        for change in self.schedule:
            changed = {name: value for name in change.__struct_fields__
                       if name != "at_s" and (value := getattr(change, name)) is not None}
            current = msgspec.structs.replace(current, **changed)
            phases.append((change.at_s, current))
        return phases


class Link(_Section):
    """Both directions of the link between the stations."""

    master_to_slave: LinkDirection = field(default_factory=LinkDirection)
    slave_to_master: LinkDirection = field(default_factory=LinkDirection)


class Limits(_Section):
    """Bounds beyond which a run is declared unstable."""

    position_bound_m: Positive = 1000.0


class Safety(_Section):
    """The stations' watchdogs and safe state (real-time runtime)."""

    watchdog_ms: PositiveMilliseconds = 50.0
    fade_ms: Milliseconds = 100.0
    stale_ms: PositiveMilliseconds = 200.0
    hold_force_limit_N: Positive = 20.0
    hold_damping_Ns_per_m: Positive | None = None

    def hold_damping(self, stiffness_N_per_m: float, heaviest_kg: float) -> float:
        """The damping of the position hold in the safe state.

        Parameters
        ----------
        stiffness_N_per_m : float
            The hold's stiffness (the PD gain K1).
        heaviest_kg : float
            The heaviest slave of the design range.

        Returns
        -------
        float
            ``hold_damping_Ns_per_m`` when set; else critical damping for the heaviest slave,
            2 sqrt(K1 m_max), so that no load in range rings while it is held.
        """
        if self.hold_damping_Ns_per_m is not None:
            return self.hold_damping_Ns_per_m
        return 2.0 * math.sqrt(stiffness_N_per_m * heaviest_kg)


class Drive(_Section):
    """The slave's robot as its controller sees it: ideal (continuous time) or a sampled drive.

    ``ideal`` closes the control law around the robot in continuous time, on the exact position and
    velocity (an infinitely fast drive). ``sampled`` runs the law as a drive does: at ``rate_hz`` (a whole
    multiple of ``timing.rate_hz``) it reads the encoder, quantised to ``encoder_resolution_m`` (0: not
    quantised) with seeded Gaussian noise of ``position_noise_m``, estimates the velocity by the backward
    difference of two samples (through a first-order filter of ``velocity_filter_hz`` unless 0), and
    holds the force it computes until the next sample, from the sample it was computed from
    (``computation_delay_samples = 0``) or from the next one (1). The other keys apply to a sampled drive
    only, and must keep their defaults with ``kind = "ideal"``.
    """

    kind: Literal["ideal", "sampled"] = "ideal"
    rate_hz: Positive = 1000.0
    encoder_resolution_m: NonNegative = 0.0
    position_noise_m: NonNegative = 0.0
    velocity_filter_hz: NonNegative = 0.0
    computation_delay_samples: Literal[0, 1] = 0

    @property
    def sample_s(self) -> float:
        """The drive's sample period, 1 / rate_hz."""
        return 1.0 / self.rate_hz


class Scenario(_Section):
    """A whole scenario file."""

    duration_s: PositiveSeconds
    name: str = ""
    seed: int = 0
    timing: Timing = field(default_factory=Timing)
    plant: Plant = field(default_factory=Plant)
    controller: Controller = field(default_factory=Controller)
    operator: Operator = field(default_factory=Operator)
    environment: Environment = field(default_factory=NoForce)
    link: Link = field(default_factory=Link)
    limits: Limits = field(default_factory=Limits)
    safety: Safety = field(default_factory=Safety)
    drive: Drive = field(default_factory=Drive)

    @property
    def samples_per_tick(self) -> int:
        """The drive's samples per tick (1 for the ideal drive)."""
        if self.drive.kind == "ideal":
            return 1
        return round(self.drive.rate_hz / self.timing.rate_hz)

    @property
    def tick_s(self) -> float:
        """Length of one tick in seconds."""
        return 1.0 / self.timing.rate_hz

    @property
    def ticks(self) -> int:
        """Number of ticks in the run, N = duration_s * rate_hz."""
        return whole_ticks(self.duration_s, self.timing.rate_hz)

    @property
    def period_ticks(self) -> int:
        """Ticks per switching period T."""
        return whole_ticks(self.controller.period_s, self.timing.rate_hz)

    @property
    def estimation_ticks(self) -> int:
        """Ticks in the estimation phase T0."""
        return whole_ticks(self.controller.estimation_s, self.timing.rate_hz)


def whole_ticks(duration_s: float, rate_hz: float) -> int:
    """Number of ticks in ``duration_s``, rounded to the nearest whole number.

    Parameters
    ----------
    duration_s : float
        A duration that :func:`semantic_errors` has checked to be a whole number of ticks.
    rate_hz : float
        The tick rate.

    Returns
    -------
    int
        ``round(duration_s * rate_hz)``.
    """
    return round(duration_s * rate_hz)


def _is_whole_ticks(duration_s: float, rate_hz: float) -> bool:
    ticks = duration_s * rate_hz
    if not math.isfinite(ticks):
        return False
    return round(ticks) >= 1 and math.isclose(ticks, round(ticks), rel_tol=TICK_MULTIPLE_TOLERANCE)


def environment_terms(environment: Environment) -> list[EnvironmentTerm]:
    """Flatten an environment into its terms.

    Parameters
    ----------
    environment : Environment
        A single term or a ``sum``.

    Returns
    -------
    list of EnvironmentTerm
        The terms whose forces add up to F_E.
    """
    if isinstance(environment, SumForce):
        return list(environment.terms)
    return [environment]


def non_finite_errors(scenario: Scenario) -> list[tuple[str, str]]:
    """Find every NaN or infinite number in a scenario, whatever field holds it.

    The scenario is walked as a whole, through every table, list and pair, so that no field can be
    forgotten: a NaN position or an infinite phase passes a plain ``float`` type, and then silently
    disables a wall, or fails deep inside the run.

    Parameters
    ----------
    scenario : Scenario
        A scenario that decoded successfully.

    Returns
    -------
    list of (str, str)
        ``(dotted key, reason)`` for every number that is not finite, with keys such as
        ``environment.phase_rad`` or ``link.master_to_slave.outages[0][1]``; empty when all are finite.
    """
    errors: list[tuple[str, str]] = []

    def visit(key: str, value: object) -> None:
        if isinstance(value, float):
            if not math.isfinite(value):
                errors.append((key, f"must be finite, not {value!r}"))
        elif isinstance(value, msgspec.Struct):
            for name in value.__struct_fields__:
                visit(f"{key}.{name}" if key else name, getattr(value, name))
        elif isinstance(value, list | tuple):
            for index, item in enumerate(value):
                visit(f"{key}[{index}]", item)

    visit("", scenario)
    return errors


def name_error(name: str) -> str | None:
    """Why a scenario name cannot be used, or None when it can.

    The name is the output directory ``runs/<name>`` when no ``--out`` is given, so it must be one plain
    directory name: not empty (the files would land in ``runs/`` itself), not ``.`` or ``..``, and without
    a path separator or NUL (``../../x`` or ``/tmp/x`` would write outside ``runs/``).

    Parameters
    ----------
    name : str
        The scenario's ``name``.

    Returns
    -------
    str or None
        The reason, in words a user can act on; None for a usable name.
    """
    if not name:
        return "must not be empty: it names the output directory runs/<name>"
    if name in (".", ".."):
        return f"{name!r} is not a directory name of its own; choose one for the output directory runs/<name>"
    for char, shown in (("/", "'/'"), ("\\", "'\\'"), ("\0", "NUL")):
        if char in name:
            return (f"{name!r} contains {shown}: the name is the output directory runs/<name>, so it must be "
                    "a single directory name, not a path")
    return None


def semantic_errors(scenario: Scenario) -> list[tuple[str, str]]:
    """Check what the field types cannot express: finiteness, the name, and relations between fields.

    Parameters
    ----------
    scenario : Scenario
        A scenario that decoded successfully.

    Returns
    -------
    list of (str, str)
        ``(dotted key, reason)`` for every violated rule; empty when the scenario is valid. When some
        number is not finite only those are reported, as the other rules compare numbers.
    """
    errors = non_finite_errors(scenario)
    if errors:
        return errors
    problem = name_error(scenario.name)
    if problem:
        errors.append(("name", problem))
    rate = scenario.timing.rate_hz
    ctrl = scenario.controller
    for key, value in (
        ("duration_s", scenario.duration_s),
        ("controller.period_s", ctrl.period_s),
        ("controller.estimation_s", ctrl.estimation_s),
    ):
        if not _is_whole_ticks(value, rate):
            errors.append(
                (key, f"{value!r} s is not a whole number of ticks at timing.rate_hz = {rate!r} "
                      f"({value * rate:.6g} ticks)")
            )
    if ctrl.estimation_s >= ctrl.period_s:
        errors.append(
            ("controller.estimation_s",
             f"T0 = {ctrl.estimation_s!r} s must be shorter than the period T = {ctrl.period_s!r} s")
        )
    low, high = ctrl.mass_range_kg
    mass = scenario.plant.slave_mass_kg
    if not low <= mass <= high:
        errors.append(
            ("plant.slave_mass_kg",
             f"{mass!r} kg is outside controller.mass_range_kg = [{low!r}, {high!r}], "
             "the uncertainty the controller is designed for")
        )
    # A sine sampled once a tick at or above rate_hz / 2 aliases to a lower frequency: the run would not
    # follow the signal that the file describes. The bound also keeps 2 pi f t far from overflowing.
    sines: list[tuple[str, SineReference | SineForce]] = []
    if isinstance(scenario.operator.reference, SineReference):
        sines.append(("operator.reference", scenario.operator.reference))
    if isinstance(scenario.environment, SumForce):
        sines += [(f"environment.terms[{i}]", t) for i, t in enumerate(scenario.environment.terms)
                  if isinstance(t, SineForce)]
    elif isinstance(scenario.environment, SineForce):
        sines.append(("environment", scenario.environment))
    for where, sine in sines:
        if sine.frequency_hz >= rate / 2:
            errors.append((f"{where}.frequency_hz",
                           f"{sine.frequency_hz!r} Hz is not below the Nyquist rate timing.rate_hz / 2 = "
                           f"{rate / 2!r} Hz: sampled once a tick, the signal would alias"))
    errors += _drive_errors(scenario)
    walls = [t for t in environment_terms(scenario.environment) if isinstance(t, Wall)]
    if len(walls) > MAX_WALLS:
        errors.append(("environment.terms", f"{len(walls)} walls; at most {MAX_WALLS} are supported"))
    for direction in ("master_to_slave", "slave_to_master"):
        link: LinkDirection = getattr(scenario.link, direction)
        prefix = f"link.{direction}"
        for index, (start_s, _) in enumerate(link.outages):
            if start_s >= scenario.duration_s:
                errors.append((f"{prefix}.outages[{index}]",
                               f"starts at {start_s!r} s, not before the end of the run "
                               f"(duration_s = {scenario.duration_s!r}): it would drop nothing"))
        reorder_without_delay = False
        for index, (from_s, phase) in enumerate(link.in_force()):
            where = f"{prefix}.schedule[{index - 1}]" if index else prefix
            if index and from_s >= scenario.duration_s:
                errors.append((f"{where}.at_s", f"{from_s!r} s is not before the end of the run "
                               f"(duration_s = {scenario.duration_s!r}): it would never apply"))
            # Reported where it starts, not again for every later entry that leaves it so.
            was_wrong = reorder_without_delay
            reorder_without_delay = phase.reorder > 0 and phase.delay_ms == 0
            if reorder_without_delay and not was_wrong:
                errors.append((f"{where}.reorder",
                               "reordering sends a message ahead of the delayed ones, so it needs "
                               f"delay_ms > 0 (as in netem); delay_ms is 0 from {from_s!r} s"))
    return errors


#: The most drive samples a tick may hold: each sample is a step of the slave's controller and robot.
MAX_SAMPLES_PER_TICK = 1000


def _drive_errors(scenario: Scenario) -> list[tuple[str, str]]:
    """The ``[drive]`` table's relations: a sampled drive's rate and filter, an ideal drive's unused keys."""
    drive, default = scenario.drive, Drive()
    method = scenario.controller.method
    if method in SAMPLED_METHODS and drive.kind != "sampled":
        return [("controller.method", f"{method!r} fits the force to phase 1's encoder samples, which "
                 "only a sampled drive has; set drive.kind = \"sampled\" (and drive.rate_hz)")]
    if drive.kind == "ideal":
        return [(f"drive.{name}", f"{getattr(drive, name)!r} applies to a sampled drive only; set "
                 "drive.kind = \"sampled\" (an ideal drive closes the law in continuous time, on the exact "
                 "position, and has no rate, encoder, filter or delay)")
                for name in drive.__struct_fields__
                if name != "kind" and getattr(drive, name) != getattr(default, name)]
    errors = []
    rate, tick_rate = drive.rate_hz, scenario.timing.rate_hz
    ratio = rate / tick_rate
    if abs(ratio - round(ratio)) > TICK_MULTIPLE_TOLERANCE * max(1.0, ratio) or round(ratio) < 1:
        errors.append(("drive.rate_hz", f"{rate!r} Hz is not a whole multiple of timing.rate_hz = "
                       f"{tick_rate!r} Hz ({ratio:.6g} samples a tick): the law switches its phases at "
                       "ticks, so every tick must hold the same whole number of samples"))
    elif ratio > MAX_SAMPLES_PER_TICK:
        errors.append(("drive.rate_hz", f"{rate!r} Hz is {ratio:.6g} samples a tick; at most "
                       f"{MAX_SAMPLES_PER_TICK} are supported (raise timing.rate_hz)"))
    elif method in SAMPLED_METHODS and round(ratio) * scenario.estimation_ticks < 5:
        errors.append(("controller.estimation_s", f"phase 1 holds {round(ratio) * scenario.estimation_ticks} "
                       f"drive samples; {method} fits four terms to them and needs at least 5 (lengthen "
                       "T0 or raise drive.rate_hz)"))
    if drive.velocity_filter_hz >= rate / 2:
        errors.append(("drive.velocity_filter_hz", f"{drive.velocity_filter_hz!r} Hz is not below the "
                       f"drive's Nyquist rate drive.rate_hz / 2 = {rate / 2!r} Hz"))
    # The safe state's hold damps the backward-difference velocity as the phase-1 brake does, and a
    # sampled damping D is stable only for D h_d / m < 2 (2 (sqrt 2 - 1) with a sample of delay).
    ctrl = scenario.controller
    lightest = ctrl.mass_range_kg[0]
    damping = scenario.safety.hold_damping(ctrl.K1, ctrl.mass_range_kg[1])
    bound = 2.0 if drive.computation_delay_samples == 0 else 2.0 * (math.sqrt(2.0) - 1.0)
    if damping * drive.sample_s / lightest >= bound:
        largest = bound * lightest / drive.sample_s
        errors.append(("safety.hold_damping_Ns_per_m",
                       f"the safe state's hold damps with {damping:.4g} N·s/m, and on this drive a damping "
                       f"of the sampled velocity is stable only below {largest:.4g} N·s/m for the lightest "
                       f"load of controller.mass_range_kg ({lightest!r} kg): D h_d / m < {bound:.3g} at "
                       "h_d = 1 / drive.rate_hz"
                       + (" with a sample of computation delay" if drive.computation_delay_samples else "")
                       + "; set safety.hold_damping_Ns_per_m below it, or raise drive.rate_hz"))
    return errors
