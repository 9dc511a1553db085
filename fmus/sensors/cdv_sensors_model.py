"""Measurement of the plant's state x1..x6 by a sensor suite: the Sensors FMU's equations.

Per channel i = 1..6 (measuring x_i of the plant, units of x_i):

    sample instants    t_k = t0 + k * Ts_i,  k = 0, 1, ...  (Ts_i = sample_period_i)
    measurement        m_k = b_i + Q_i(x_i(t_k) + sigma_i * w_k),  w_k ~ N(0, 1), white
    quantization       Q_i(v) = q_i * floor(v / q_i + 1/2)   (q_i = quantum_i; q_i = 0: Q(v) = v)
    transport delay    m_k becomes available at t_k + D_i    (D_i = delay_i)
    output             y_i(t) = m_k of the latest k with t_k + D_i <= t (zero-order hold);
                       0 before the first measurement arrives (t < t0 + D_i)

so (y_i - b_i) is always a multiple of q_i (the bias is a calibration offset of the reported
value, applied after the converter). With `ideal`, y_i = x_i exactly.

Time is counted in ticks of the communication step h (`h_comm`): Ts_i = N_i h (N_i >= 1) and
D_i = n_i h (n_i >= 0) must be whole multiples, so that every sample instant and every arrival
lies on the master's grid t0 + j h and no rounding of times can move a sample. The noise w_k of
channel i is the k-th standard normal draw of the channel's own generator
random.Random(f"cdv-sensors:{seed}:{i}") (seeded through SHA-512 of that string: the same on
every platform and Python build, independent of PYTHONHASHSEED). One draw is made per sample
instant, whatever sigma is (a different sigma scales the same sequence) and however often
the host reads the outputs, so a run repeats bit for bit for the same seed.

This module is pure Python (standard library only, no FMI). Its file name is unique across the
project's FMUs (PythonFMU #228): inside the FMU it is imported as a top-level module.
"""
from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass, field, fields
from typing import Sequence

N_CHANNELS = 6
#: the quantities measured by channels 1..6
MEASURED = ("x1", "x2", "x3", "x4", "x5", "x6")
UNITS = ("m", "m/s", "rad", "rad/s", "rad", "rad/s")
#: relative tolerance for "a whole multiple of h_comm"
GRID_TOL = 1e-9

# Default sensor suite (fmus/sensors/README.md gives the reasoning and sources of each value).
_ENC_COUNTS = 40000                          # 10 000-line optical encoder, x4 quadrature
_ENC_Q = 2.0 * math.pi / _ENC_COUNTS         # 1.5708e-4 rad per count
_SPEED_WINDOW = 0.010                        # the drive's speed estimate: counts over 10 ms
_BUS = 1e-3                                  # one fieldbus cycle of transport delay


@dataclass(frozen=True)
class Channel:
    """One measurement channel (units of the measured x_i)."""
    sigma: float            # standard deviation of the white Gaussian noise, >= 0
    bias: float             # constant offset of the reported value
    quantum: float          # resolution of the converter, >= 0 (0 = none)
    sample_period: float    # Ts, s: a positive whole multiple of h_comm
    delay: float            # transport delay D, s: a non-negative whole multiple of h_comm


#: channel defaults: the realistic suite of fmus/sensors/README.md
DEFAULT_CHANNELS = (
    # x1: draw-wire position sensor (incremental output, 0.1 mm resolution) on the platform
    Channel(sigma=1e-4, bias=0.0, quantum=1e-4, sample_period=1e-3, delay=_BUS),
    # x2: Doppler velocity log, 10 Hz, 0.5 cm/s single-ping noise, 1 mm/s offset, 50 ms latency
    Channel(sigma=5e-3, bias=1e-3, quantum=1e-4, sample_period=0.1, delay=0.05),
    # x3: guide-wheel encoder (40 000 counts/rev)
    Channel(sigma=0.0, bias=0.0, quantum=_ENC_Q, sample_period=1e-3, delay=_BUS),
    # x4: guide-wheel speed from the encoder's counts over 10 ms (group delay 5 ms + bus)
    Channel(sigma=0.0, bias=0.0, quantum=_ENC_Q / _SPEED_WINDOW, sample_period=1e-3,
            delay=_BUS + _SPEED_WINDOW / 2.0),
    # x5: winch-drum encoder (40 000 counts/rev)
    Channel(sigma=0.0, bias=0.0, quantum=_ENC_Q, sample_period=1e-3, delay=_BUS),
    # x6: winch-drum speed, as x4
    Channel(sigma=0.0, bias=0.0, quantum=_ENC_Q / _SPEED_WINDOW, sample_period=1e-3,
            delay=_BUS + _SPEED_WINDOW / 2.0),
)

#: per-channel parameter stems (the FMU's parameters are f"{stem}{i}", i = 1..6) and their
#: meaning, in the units of the measured x_i
CHANNEL_DOC = {
    "sigma": "standard deviation of the white Gaussian measurement noise (>= 0)",
    "bias": "constant offset added to the reported value (after quantization)",
    "quantum": "resolution: the reported value minus bias is a multiple of it (0 = none)",
    "sample_period": "time between samples, s (a whole multiple of h_comm; zero-order hold "
                     "in between)",
    "delay": "transport delay from sampling to output, s (a whole multiple of h_comm, >= 0)",
}


@dataclass(frozen=True)
class SensorParams:
    """The sensor suite: six channels, the seed, the grid and the ideal switch."""
    channels: tuple[Channel, ...] = DEFAULT_CHANNELS
    seed: int = 0
    ideal: bool = False
    h_comm: float = 1e-3

    @classmethod
    def from_flat(cls, values: dict) -> "SensorParams":
        """From the FMU's flat parameters sigma1..6, bias1..6, quantum1..6, sample_period1..6,
        delay1..6, seed, ideal, h_comm (a missing one takes its default)."""
        chans = []
        for i, d in enumerate(DEFAULT_CHANNELS, start=1):
            chans.append(Channel(**{f.name: values.get(f"{f.name}{i}", getattr(d, f.name))
                                    for f in fields(Channel)}))
        return cls(tuple(chans), int(values.get("seed", 0)), bool(values.get("ideal", False)),
                   float(values.get("h_comm", 1e-3)))

    def validate(self) -> None:
        """Raise ValueError naming the first invalid parameter (FMU names: sigma3, delay5, ..)."""
        h = self.h_comm
        if not (isinstance(h, (int, float)) and math.isfinite(h) and h > 0.0):
            raise ValueError(f"parameter h_comm = {h} must be a finite number > 0")
        if len(self.channels) != N_CHANNELS:
            raise ValueError(f"{len(self.channels)} channels given, expected {N_CHANNELS}")
        for i, c in enumerate(self.channels, start=1):
            for f in fields(Channel):
                v = getattr(c, f.name)
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise ValueError(f"parameter {f.name}{i} = {v} is not a finite number")
            for name in ("sigma", "quantum"):
                if getattr(c, name) < 0.0:
                    raise ValueError(f"parameter {name}{i} = {getattr(c, name)} must be >= 0")
            if c.sample_period <= 0.0:
                raise ValueError(f"parameter sample_period{i} = {c.sample_period} s must be > 0")
            ticks(f"sample_period{i}", c.sample_period, h)
            if c.delay < 0.0:
                raise ValueError(f"parameter delay{i} = {c.delay} s must be >= 0")
            ticks(f"delay{i}", c.delay, h)


def ticks(name: str, value: float, h: float) -> int:
    """value / h as a whole number of communication steps; ValueError naming `name` if value
    is not a whole multiple of h (relative tolerance GRID_TOL)."""
    n = round(value / h)
    if abs(value - n * h) > GRID_TOL * max(abs(value), h):
        raise ValueError(f"parameter {name} = {value!r} s is not a whole multiple of the "
                         f"communication step h_comm = {h!r} s (sample instants and arrivals "
                         "must lie on the master's grid)")
    return n


_TICKS: dict = {}


def channel_ticks(p: SensorParams) -> tuple:
    """((sample period, delay) in ticks of h_comm, per channel) of a validated p: computed
    once per parameter set (cached by identity, the object held; every step needs them)."""
    entry = _TICKS.get(id(p))
    if entry is not None and entry[0] is p:
        return entry[1]
    out = tuple((ticks("", c.sample_period, p.h_comm), ticks("", c.delay, p.h_comm))
                for c in p.channels)
    if len(_TICKS) > 64:
        _TICKS.clear()
    _TICKS[id(p)] = (p, out)
    return out


def generators(seed: int) -> list[random.Random]:
    """One independent generator per channel, seeded from (seed, channel)."""
    return [random.Random(f"cdv-sensors:{int(seed)}:{i}") for i in range(1, N_CHANNELS + 1)]


def draw(rng: random.Random) -> float:
    """The next standard normal draw w_k of a channel (normalvariate keeps no hidden pair
    cache, unlike gauss, so the generator's state is all of the channel's noise state)."""
    return rng.normalvariate(0.0, 1.0)


def quantize(v: float, q: float) -> float:
    """Q(v) = q * floor(v / q + 1/2): round to the nearest multiple of q (halves upwards, the
    same for both signs, unlike Python's round-half-even); q = 0: v."""
    return v if q == 0.0 else q * math.floor(v / q + 0.5)


def measure(x: float, w: float, c: Channel) -> float:
    """m = b + Q(x + sigma * w): the measured value of true value x with standard draw w."""
    return c.bias + quantize(x + c.sigma * w, c.quantum)


@dataclass
class SensorState:
    """What the sensor remembers between communication points (all plain data).

    tick: the current communication point is t0 + tick * h_comm.
    held: y_i being output (the latest arrived measurement; 0 before the first).
    lines: per channel, the measurements taken and not yet arrived, (arrival tick, value).
    w_next: per channel, the standard draw of the next sample (drawn when the previous sample
        was taken, so reading an output never draws).
    rngs: per channel, the generator (random.Random; getstate()/setstate() copy it).
    """
    tick: int = 0
    held: list = field(default_factory=lambda: [0.0] * N_CHANNELS)
    lines: list = field(default_factory=lambda: [deque() for _ in range(N_CHANNELS)])
    w_next: list = field(default_factory=lambda: [0.0] * N_CHANNELS)
    rngs: list = field(default_factory=list)


def initial_state(p: SensorParams) -> SensorState:
    rngs = generators(p.seed)
    return SensorState(0, [0.0] * N_CHANNELS, [deque() for _ in range(N_CHANNELS)],
                       [draw(r) for r in rngs], rngs)


def output(i: int, x: float, s: SensorState, p: SensorParams) -> float:
    """y_i at the current communication point (channel index i = 0..5), given the true x_i
    just set. It depends on x only when ideal, or when delay_i = 0 and now is a sample instant
    (the sample taken now is output now); it never changes the state."""
    return outputs((i,), (x,), s, p)[0]


def outputs(idx: Sequence[int], xs: Sequence[float], s: SensorState,
            p: SensorParams) -> list[float]:
    """[y_i for i in idx] (`output`, every channel of a read at once) given the true values
    xs of those channels."""
    if p.ideal:
        return list(xs)
    n_t = channel_ticks(p)
    tick, chans, w, held = s.tick, p.channels, s.w_next, s.held
    out = []
    for i, x in zip(idx, xs):
        c = chans[i]
        out.append(measure(x, w[i], c) if c.delay == 0.0 and tick % n_t[i][0] == 0
                   else held[i])
    return out


def advance(s: SensorState, xs: Sequence[float], m: int, p: SensorParams) -> None:
    """Advance the state in place by m >= 1 communication ticks with the true values xs
    (x1..x6) held over them: take the samples due at ticks tick .. tick + m - 1, then hold the
    latest measurement that has arrived by tick + m."""
    if p.ideal:
        s.tick += m
        return
    tick = s.tick
    end = tick + m
    w, rngs, held = s.w_next, s.rngs, s.held
    for i, (c, (n_s, n_d), line, x) in enumerate(zip(p.channels, channel_ticks(p), s.lines, xs)):
        for j in range(-(-tick // n_s) * n_s, end, n_s):  # the sample ticks >= tick
            line.append((j + n_d, measure(x, w[i], c)))
            w[i] = draw(rngs[i])
        while line and line[0][0] <= end:
            held[i] = line.popleft()[1]
    s.tick = end
