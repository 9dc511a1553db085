"""The Sensors FMU (issue 9, item 1): noise statistics, seed repeatability, quantization,
hold, delay, ideal pass-through and bad parameters, through fmpy; and the pure model."""
from __future__ import annotations

import math

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu

from cdvsim.fmus.sensors import cdv_sensors_model as sm
from cdvsim.master import build
from fmi_helpers import open_fmu, rejection_log

H = 1e-3  # communication step of these tests (= the FMU's default h_comm), s
X = [f"x{i}" for i in range(1, 7)]
Y = [f"y{i}" for i in range(1, 7)]


@pytest.fixture(scope="module")
def sensors_fmu(tmp_path_factory):
    """Only this FMU, built from the sources."""
    return build.build_fmu("Sensors", tmp_path_factory.mktemp("sensors"))


def clean(**overrides) -> dict:
    """Start values of six noise-free, unquantized, unbiased, undelayed 1 ms channels, then
    `overrides` (e.g. sigma3=0.1)."""
    start = {}
    for i in range(1, 7):
        start.update({f"sigma{i}": 0.0, f"bias{i}": 0.0, f"quantum{i}": 0.0,
                      f"sample_period{i}": H, f"delay{i}": 0.0})
    start.update(overrides)
    return start


def run(fmu, start: dict, n: int, x=lambda t: [0.0] * 6, instance="s", reads=1) -> np.ndarray:
    """y1..y6 at t_0..t_n-1 (read after setting x(t_k), before the step, as a Gauss-Seidel
    master does), `reads` reads per communication point (0: read only every other point)."""
    f = open_fmu(fmu, instance=instance, start=start)
    out = np.full((n, 6), np.nan)
    try:
        for k in range(n):
            t = k * H
            f.set(**dict(zip(X, x(t))))
            for _ in range(reads if reads else k % 2 == 0):
                out[k] = f.get(*Y)
            f.slave.doStep(currentCommunicationPoint=t, communicationStepSize=H)
    finally:
        f.close()
    return out


# --- the FMU as an FMU ----------------------------------------------------------------------

def test_fmu_validates_and_declares_its_dependencies(sensors_fmu):
    assert validate_fmu(str(sensors_fmu)) == []
    from fmpy import read_model_description
    md = read_model_description(str(sensors_fmu))
    deps = {o.variable.name: [d.name for d in o.dependencies] for o in md.outputs}
    # y_i depends on x_i (ideal, or delay_i = 0 at a sample instant); on nothing else
    assert deps == {f"y{i}": [f"x{i}"] for i in range(1, 7)}
    params = {v.name for v in md.modelVariables if v.causality == "parameter"}
    assert params == {f"{s}{i}" for s in sm.CHANNEL_DOC for i in range(1, 7)} | {
        "seed", "ideal", "h_comm"}


def test_defaults_are_the_documented_suite(sensors_fmu):
    from fmpy import read_model_description
    md = read_model_description(str(sensors_fmu))
    start = {v.name: float(v.start) for v in md.modelVariables
             if v.causality == "parameter" and v.type == "Real"}
    for i, c in enumerate(sm.DEFAULT_CHANNELS, start=1):
        for s in sm.CHANNEL_DOC:
            # the XML's start values carry 16 significant digits (pythonfmu), the FMU itself
            # starts from the exact defaults (test_fmu_gives_the_pure_models_numbers)
            assert start[f"{s}{i}"] == pytest.approx(getattr(c, s), rel=1e-15, abs=0)
    assert start["quantum3"] == pytest.approx(2 * math.pi / 40000)  # 40 000 counts/rev
    sm.SensorParams().validate()


# --- noise ----------------------------------------------------------------------------------

def test_noise_statistics(sensors_fmu):
    """Mean and standard deviation of y - x - bias against 0 and sigma, each within 3 standard
    errors (sigma/sqrt(N) for the mean, sigma/sqrt(2(N-1)) for the standard deviation); lag-1
    autocorrelation within 3/sqrt(N) (white); channels uncorrelated (3/sqrt(N))."""
    sig = [0.01, 0.02, 1e-3, 0.5, 2e-3, 3.0]
    bias = [0.1, -0.2, 0.0, 1.0, 5e-3, -3.0]
    n = 3000
    y = run(sensors_fmu, clean(**{f"sigma{i + 1}": s for i, s in enumerate(sig)},
                               **{f"bias{i + 1}": b for i, b in enumerate(bias)}, seed=11),
            n, x=lambda t: [0.3 * t] * 6)
    truth = 0.3 * np.arange(n) * H
    for i in range(6):
        e = y[:, i] - truth - bias[i]
        assert abs(e.mean()) <= 3 * sig[i] / math.sqrt(n), i
        assert abs(e.std(ddof=1) - sig[i]) <= 3 * sig[i] / math.sqrt(2 * (n - 1)), i
        r1 = np.corrcoef(e[:-1], e[1:])[0, 1]
        assert abs(r1) <= 3 / math.sqrt(n), (i, r1)
    c = np.corrcoef(((y - truth[:, None] - np.array(bias)) / np.array(sig)).T)
    assert np.max(np.abs(c - np.eye(6))) <= 3 / math.sqrt(n)


def test_seed_repeats_and_the_host_call_pattern_does_not_matter(sensors_fmu):
    start = clean(**{f"sigma{i}": 0.1 for i in range(1, 7)}, sample_period2=5 * H,
                  delay3=3 * H, quantum4=0.05, seed=7)
    n, x = 300, (lambda t: [math.sin(3 * t)] * 6)
    a = run(sensors_fmu, start, n, x, "a")
    b = run(sensors_fmu, start, n, x, "b", reads=3)        # read three times per point
    c = run(sensors_fmu, start, n, x, "c", reads=0)        # read every other point only
    d = run(sensors_fmu, {**start, "seed": 8}, n, x, "d")
    assert a.tobytes() == b.tobytes()
    np.testing.assert_array_equal(c[::2], a[::2])
    assert np.all(np.isnan(c[1::2]))
    assert np.all(a[10:, [0, 1, 2, 4, 5]] != d[10:, [0, 1, 2, 4, 5]])  # unquantized channels
    # the channels draw from their own generators: a channel's noise does not depend on
    # another channel's settings
    e = run(sensors_fmu, {**start, "sigma1": 0.0, "sample_period6": 10 * H}, n, x, "e")
    np.testing.assert_array_equal(e[:, 1:5], a[:, 1:5])


def test_fmu_gives_the_pure_models_numbers(sensors_fmu):
    """Defaults (the realistic suite), seed 3: the FMU equals cdv_sensors_model bit for bit."""
    x = lambda t: [1 + t, 1.0, 0.9 + t, 1.0 + 0.1 * math.sin(9 * t), 1.1 + t, 1.0]
    n = 250
    y = run(sensors_fmu, {"seed": 3}, n, x)
    p = sm.SensorParams(seed=3)
    s = sm.initial_state(p)
    for k in range(n):
        xs = x(k * H)
        assert list(y[k]) == [sm.output(i, xs[i], s, p) for i in range(6)], k
        sm.advance(s, xs, 1, p)
    assert np.all(y[200:] != 0.0)  # the 50 ms DVL latency has passed


# --- quantization, hold, delay, ideal ------------------------------------------------------

def test_quantization_after_noise_before_bias(sensors_fmu):
    q, b = [0.01, 1e-3, 2 * math.pi / 40000, 0.1, 0.5, 1e-4], [0.003, 0.0, -1e-4, 0.05, 0.2, 0.0]
    n = 400
    y = run(sensors_fmu, clean(**{f"quantum{i + 1}": v for i, v in enumerate(q)},
                               **{f"bias{i + 1}": v for i, v in enumerate(b)},
                               sigma1=0.004, seed=5),
            n, x=lambda t: [2.0 * t - 0.3] * 6)
    truth = 2.0 * np.arange(n) * H - 0.3
    for i in range(6):
        r = (y[:, i] - b[i]) / q[i]
        np.testing.assert_allclose(r, np.round(r), rtol=0, atol=1e-6)
        if i > 0:  # noise-free: the nearest multiple of q
            assert np.max(np.abs(y[:, i] - b[i] - truth)) <= q[i] / 2 * (1 + 1e-9)


def test_zero_order_hold_between_samples(sensors_fmu):
    periods = [10, 7, 1, 25, 3, 100]  # ticks
    n = 300
    y = run(sensors_fmu, clean(**{f"sample_period{i + 1}": p * H for i, p in enumerate(periods)}),
            n, x=lambda t: [5.0 * t] * 6)
    k = np.arange(n)
    for i, p in enumerate(periods):
        # the sample taken at t_j = floor(k/p)*p*h, held until the next one
        np.testing.assert_array_equal(y[:, i], 5.0 * ((k // p) * p * H))


def test_transport_delay(sensors_fmu):
    """A ramp: y(t_k) = x(t_k - D) exactly, and 0 before the first measurement arrives."""
    delays = [1, 5, 0, 37, 2, 10]  # ticks
    n = 200
    y = run(sensors_fmu, clean(**{f"delay{i + 1}": d * H for i, d in enumerate(delays)},
                               sample_period6=4 * H), n, x=lambda t: [0.7 * t + 0.1] * 6)
    k = np.arange(n)
    for i, d in enumerate(delays):
        j = k - d
        if i == 5:  # sampled every 4 ticks, then delayed
            j = ((k - d) // 4) * 4
        expect = np.where(k >= d, 0.7 * (j * H) + 0.1, 0.0)
        np.testing.assert_array_equal(y[:, i], expect)


def test_ideal_passes_the_states_through(sensors_fmu):
    f = open_fmu(sensors_fmu, instance="ideal", start={"ideal": True, "sigma1": 5.0,
                                                      "delay2": 0.1})
    t = 0.0
    for k, dt in enumerate((1e-3, 3.3e-4, 0.05, 1e-3)):  # any step size when ideal
        xs = [math.pi * (k + 1) * 10 ** -i for i in range(6)]
        f.set(**dict(zip(X, xs)))
        assert f.get(*Y) == xs
        f.slave.doStep(currentCommunicationPoint=t, communicationStepSize=dt)
        t += dt
    f.close()


def test_simulate_fmu_defaults(sensors_fmu):
    """fmpy.simulate_fmu on its own: the default suite measures a state held at x = 0.5."""
    from fmpy import simulate_fmu
    res = simulate_fmu(str(sensors_fmu), start_time=0.0, stop_time=0.2, step_size=H,
                       output_interval=H, start_values={**{x: 0.5 for x in X}, "seed": 1},
                       output=Y)
    last = res[-1]
    assert abs(last["y1"] - 0.5) < 1e-3 and abs(last["y3"] - 0.5) < 1e-4
    assert abs(last["y2"] - 0.5) < 0.03 and last["y4"] == pytest.approx(0.5, abs=8e-3)


# --- bad parameters, bad steps -------------------------------------------------------------

@pytest.mark.parametrize("name,value,why", [
    ("sigma3", -0.1, "must be >= 0"), ("quantum2", -1e-3, "must be >= 0"),
    ("sample_period4", 0.0, "must be > 0"), ("sample_period1", 1.5e-3, "whole multiple"),
    ("delay6", -1e-3, "must be >= 0"), ("delay5", 2.5e-4, "whole multiple"),
    ("bias1", float("nan"), "not a finite"), ("h_comm", 0.0, "must be a finite number > 0"),
])
def test_fmu_rejects_bad_parameters(sensors_fmu, name, value, why):
    log = rejection_log(sensors_fmu, name, value)
    assert f"parameter {name} = " in log and why in log


@pytest.mark.parametrize("t,dt,why", [(0.0, 1.5e-3, "not a whole multiple of h_comm"),
                                      (2e-3, 1e-3, "not the current communication point")])
def test_fmu_refuses_steps_off_its_grid(sensors_fmu, t, dt, why):
    f = open_fmu(sensors_fmu, instance="grid")
    f.slave.doStep(currentCommunicationPoint=0.0, communicationStepSize=2e-3)  # 2 ticks: fine
    good = f.get(*Y)
    with pytest.raises(FMICallException, match="status 2"):  # fmi2Discard
        f.slave.doStep(currentCommunicationPoint=2e-3 + t, communicationStepSize=dt)
    assert why in f.messages()
    assert f.get(*Y) == good
    f.close()


def test_pure_model_names_the_parameter():
    with pytest.raises(ValueError, match="parameter sample_period2 .* whole multiple"):
        sm.SensorParams.from_flat({"sample_period2": 0.1005}).validate()
    sm.SensorParams.from_flat({"sample_period2": 0.1005, "h_comm": 5e-4}).validate()


# --- the sensors scenarios and the true tracking error (metrics) ---------------------------

def test_metrics_true_error_and_torque_rms():
    from cdvsim.master import metrics
    t = np.arange(11) * 0.1
    x1, tau = 1.0 + t + 0.01 * np.sin(7 * t), 100.0 * np.cos(3 * t)
    cols = ["plant.x1", "plant.tau_s", "controller.x1d"]
    rows = np.column_stack([x1, tau, 1.0 + t]).tolist()
    w = t >= 0.5 - 1e-12
    e = (x1 - (1.0 + t))[w]
    for ref in (lambda s: 1.0 + s, None):  # a reference function, else the recorded column
        m = metrics.compute(cols, t, rows, (0.5, 1.0), 0.1, None, ref)
        assert m["errors"]["x1_true"] == pytest.approx(
            {"mean_abs": np.mean(np.abs(e)), "max_abs": np.max(np.abs(e)), "mse": np.mean(e * e)},
            rel=1e-12)
        assert m["tau_s_rms"] == pytest.approx(np.sqrt(np.mean(tau[w] ** 2)), rel=1e-12)
    m = metrics.compute(cols[:1], t, [[v] for v in x1], (0.5, 1.0), 0.1, None)
    assert m["errors"]["x1_true"] == {"mean_abs": None, "max_abs": None, "mse": None}
    assert m["tau_s_rms"] is None


def _short_run(scenario, stop, sets=()):
    from cdvsim.master import run_cmd
    prep = run_cmd.shorten(run_cmd.prepare(scenario, sets=list(sets)), stop)
    res = run_cmd.execute(prep, "cosim")
    assert res.status == "ok", res.error
    return res, run_cmd.summary(prep, res, "cosim")


def test_sensors_scenario_ideal_is_the_plain_case_and_noise_separates_z1_from_x1_true():
    from cdvsim.master.scenario import find_scenario
    plain, m0 = _short_run(find_scenario("case2"), 0.3)
    ideal, m1 = _short_run(find_scenario("case2_sensors"), 0.3, ["sensors.ideal=true"])
    i0, i1 = plain.columns.index("plant.x1"), ideal.columns.index("plant.x1")
    assert [r[i0] for r in plain.rows] == [r[i1] for r in ideal.rows]
    assert m1["errors"]["x1_true"] == m0["errors"]["x1_true"]
    # the true error is plant.x1 - x1d with Case 2's reference; the controller's z1 is its
    # state estimate's error, which noise-free sensors make nearly the same
    assert m0["errors"]["x1_true"]["max_abs"] == pytest.approx(
        m0["errors"]["z1"]["max_abs"], rel=1e-4)
    assert m0["tau_s_rms"] > 0
    noisy, m2 = _short_run(find_scenario("case2_sensors"), 0.3)
    assert m2["errors"]["x1_true"]["mean_abs"] != m2["errors"]["z1"]["mean_abs"]
    y = np.array([r[noisy.columns.index("sensors.y1")] for r in noisy.rows])
    x = np.array([r[noisy.columns.index("plant.x1")] for r in noisy.rows])
    assert 0.5e-3 < np.std(y - x) < 2e-3  # sigma1 = 1 mm


def test_true_error_of_an_external_reference():
    """trajectory_case 0: x1d is the input table driving controller.x1d."""
    from cdvsim.master.scenario import find_scenario
    _, m = _short_run(find_scenario("case1_external_reference"), 0.2)
    assert m["errors"]["x1_true"]["max_abs"] == pytest.approx(m["errors"]["z1"]["max_abs"],
                                                              rel=1e-4)
