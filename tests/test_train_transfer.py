"""Training that transfers (pendulab.train.transfer and its use in the REINFORCE kernel):
randomized plants, the rig's sensing in the loop, taps, the shaped reward, the odd policy,
recipes and their checks.

The kernel's transfer episode is checked against an independent NumPy transcription of
the same closed loop, built on pendulab.sensing's host-side filter design and the core's
model and integrator with ``xp = numpy``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pendulab.train as T
from pendulab.cli.train import parse_angle, parse_randomize
from pendulab.errors import PendulabError
from pendulab.integrators import get_integrator
from pendulab.models import get_model
from pendulab.params import NAMES, Params
from pendulab.sensing import quantize, velocity_filter
from pendulab.train import chunks as C
from pendulab.train import reinforce as R
from pendulab.train.gaussian import policy_outputs
from pendulab.train.transfer import Transfer, odd_layers, transfer_spec
from pendulab.virtual_lab import load_config

OUT_OF_RANGE = "is out of range: allowed"
#: Every transfer piece at once, strong enough to matter within 300 steps.
ALL = dict(model="lab", seeds=(3,), horizon=300, window=20, threshold=250.0,
           max_episodes=40, lr=5e-3, checkpoint_every=20, dtype="float64",
           randomize={"B_c": 0.5, "K_m": [-0.1, 0.2]}, delay=2, velocity="filter",
           x_resolution=2.27485e-05, alpha_resolution=2 * math.pi / 4096,
           x_noise=1e-4, alpha_noise=2e-3, tap_rate=3.0, tap_angle=0.1, reward_x=0.5,
           reward_alpha=0.3, reward_voltage=0.1, x_threshold=0.3)


def _rollout(cfg: T.TrainConfig, seed: int = 3):
    """One update's rollout of one seed with zero action noise (a = the mean network)."""
    cfg = cfg.resolved()
    spec, hp = C.kernel_spec(cfg), C.hyper(cfg)
    physics = R.physics_leaves(Params(**cfg.params), spec.np_dtype)
    state = R.init_state(spec, np.array([seed]))
    seeds = jnp.array([seed])
    z0, noise = R.episode_noise(spec, hp, seeds, state.episode)
    extras = R.episode_extras(spec, seeds, state.episode, physics)
    out = jax.jit(lambda p, z0, n, ex: R.rollout(spec, hp, p, physics, z0, n,
                                                 jnp.ones(1, bool), ex)
                  )(state.params, z0, jnp.zeros_like(noise), extras)
    return cfg, spec, state, np.asarray(z0)[0, 0], extras, out


def _mean(layers, o, odd: bool) -> float:
    def f(v):
        h = v
        for i, (W, b) in enumerate(layers):
            h = W @ h + b
            if i < len(layers) - 1:
                h = np.maximum(h, 0.0)
        return h
    return (f(o)[0] - f(-o)[0]) / 2 if odd else f(o)[0]


def _numpy_episode(cfg, layers, z0, extras, odd: bool):
    """The transfer episode, transcribed: observations, voltages, rewards, steps."""
    tr = transfer_spec(cfg)
    f = velocity_filter(2 * math.pi * cfg.filter_cutoff_hz, cfg.filter_damping, cfg.h)
    rest = np.linalg.solve(np.eye(2) - f.A, f.B)
    p = extras.physics
    p = Params(**{n: float(np.asarray(getattr(p, n))[0]) for n in NAMES})
    noise = np.asarray(extras.obs_noise)[:, :, 0]
    kicks = np.asarray(extras.kicks)[:, 0]
    q = np.array(tr.q)
    step, model = get_integrator(cfg.integrator), get_model(cfg.model)
    # the warm-up: linear motion ending at z0, from rest at its first sample
    pos0, vel0 = np.array([z0[0], z0[2]]), np.array([z0[1], z0[3]])
    hist = [quantize(pos0 + vel0 * (-(tr.n_hist - j) * cfg.h), q, np) for j in range(tr.n_hist)]
    w = np.stack([hist[0][c] * rest for c in range(2)])
    for y in hist:
        w = np.stack([f.A @ w[c] + f.B * y[c] for c in range(2)])

    def observe(z, k):
        nonlocal w
        y = quantize(np.array([z[0], z[2]]) + noise[k], q, np)
        v = np.array([f.C @ w[c] + f.D * y[c] for c in range(2)])
        w = np.stack([f.A @ w[c] + f.B * y[c] for c in range(2)])
        return np.array([y[0], v[0], y[1], v[1]])

    z, fifo = np.array(z0, float), [0.0] * tr.delay
    obs, volts, rewards = [observe(z, 0)], [], []
    for t in range(cfg.horizon):
        V = 10.0 * np.clip(_mean(layers, obs[-1], odd), -1, 1)
        fifo.append(V)
        V_plant = fifo.pop(0)
        z = np.array(step(model, tuple(z), V_plant, p, cfg.h, np))
        z[3] += kicks[t + 1]
        volts.append(V)
        inside = abs(z[0]) <= cfg.x_threshold and abs(z[2]) <= cfg.alpha_threshold
        if not inside:
            return np.array(obs), np.array(volts), np.array(rewards), t
        rewards.append(1 - cfg.reward_x * (z[0] / cfg.x_threshold) ** 2
                       - cfg.reward_alpha * (z[2] / cfg.alpha_threshold) ** 2
                       - cfg.reward_voltage * (V / cfg.action_scale) ** 2)
        obs.append(observe(z, t + 1))
    return np.array(obs[:-1]), np.array(volts), np.array(rewards), cfg.horizon


@pytest.mark.slow
@pytest.mark.parametrize("symmetry", ["none", "odd"])
def test_transfer_episode_is_the_transcribed_closed_loop(symmetry):
    """Randomized plant, quantized noisy encoders, the 10 Hz filter warmed by the hand's
    motion, a 2-sample delay, taps and the shaped reward: the kernel's stored
    observations, actions and rewards equal a NumPy transcription of the loop (float64)."""
    cfg, spec, state, z0, extras, out = _rollout(
        T.TrainConfig(**{**ALL, "tap_rate": 20.0}, symmetry=symmetry))
    assert spec.transfer.sensing
    layers = [(np.asarray(W)[0], np.asarray(b)[0]) for W, b in state.params]
    layers[-1] = (layers[-1][0][:1], layers[-1][1][:1])
    obs, volts, rewards, steps = _numpy_episode(cfg, layers, z0, extras, symmetry == "odd")
    assert int(out.R[0, 0]) == steps and steps > 20
    n = len(rewards)
    assert np.count_nonzero(np.asarray(extras.kicks)[1:n + 1, 0]) >= 2  # taps were felt
    np.testing.assert_allclose(np.asarray(out.s)[:n, 0, 0], obs[:n], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(10 * np.clip(np.asarray(out.a)[:n, 0, 0], -1, 1), volts[:n],
                               rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(out.r)[:n, 0, 0], rewards, rtol=0, atol=1e-12)
    assert not np.asarray(out.r)[n:, 0, 0].any()


def test_paper_recipe_compiles_the_paper_program():
    """Every transfer option off: the kernel's Transfer is the default, no extra draws."""
    cfg = T.preset("paper").resolved()
    spec = C.kernel_spec(cfg)
    assert spec.transfer == Transfer() and not spec.transfer.draws
    assert R.episode_extras(spec, jnp.array([0]), jnp.array([0]), None) is None


def test_draws_are_a_function_of_seed_and_episode():
    cfg = T.TrainConfig(**ALL).resolved()
    spec = C.kernel_spec(cfg)
    phys = R.physics_leaves(Params(), spec.np_dtype)

    def draw(seed, ep):
        return R.episode_extras(spec, jnp.array([seed]), jnp.array([ep]), phys)

    a, b, c = draw(3, 7), draw(3, 7), draw(3, 8)
    assert all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b),
                                                     strict=True))
    assert not np.array_equal(a.kicks, c.kicks)
    bc = np.asarray(a.physics.B_c) / Params().B_c - 1
    km = np.asarray(a.physics.K_m) / Params().K_m - 1
    assert abs(bc[0]) <= 0.5 and -0.1 <= km[0] <= 0.2
    assert float(np.asarray(a.physics.m_c)[0]) == Params().m_c


def test_odd_policy_export_is_exact_and_odd():
    """The odd policy's file is a plain ReLU network (twice as wide) equal to the kernel's
    mean (f(s) - f(-s)) / 2, and V(-s) = -V(s)."""
    rng = np.random.default_rng(0)
    layers = [(rng.normal(size=(36, 4)), rng.normal(size=36)),
              (rng.normal(size=(10, 36)), rng.normal(size=10)),
              (rng.normal(size=(2, 10)), rng.normal(size=2))]
    cfg = T.TrainConfig(symmetry="odd").resolved()
    policy = T.export_policy(cfg, layers, {})
    assert policy.metadata["symmetry"] == "odd"
    assert [np.shape(W) for W in policy.weights] == [(72, 4), (20, 72), (1, 20)]
    z = rng.normal(scale=0.3, size=(50, 4))
    mean_layers = [*layers[:2], (layers[2][0][:1], layers[2][1][:1])]
    want = np.array([10 * np.clip(_mean(mean_layers, zi, True), -1, 1) for zi in z])
    np.testing.assert_allclose(np.asarray(policy(z)), want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(policy(-z)), -np.asarray(policy(z)), atol=1e-12)
    # the kernel's odd outputs, lane layout
    lanes = [(jnp.asarray(W)[..., None], jnp.asarray(b)[..., None]) for W, b in layers]
    m, _ = policy_outputs(lanes, jnp.asarray(z[:1].T), "odd")
    np.testing.assert_allclose(float(m[0]), _mean(mean_layers, z[0], True), rtol=1e-12)
    with pytest.raises(ValueError):
        odd_layers(layers[:0])


@pytest.mark.slow
def test_randomized_noisy_run_resumes_to_the_same_result(tmp_path):
    cfg = T.TrainConfig(**{**ALL, "dtype": "float32", "horizon": 100, "max_episodes": 60})
    whole = T.train(cfg, tmp_path / "whole")
    run = tmp_path / "run"
    stopped = T.train(cfg, run, callback=lambda info: info.calls < 1)
    assert stopped.status == "stopped"
    done = T.resume(run)
    assert done.status == "complete"
    rows = [(run / "metrics.csv"), (tmp_path / "whole" / "metrics.csv")]
    a, b = ([tuple(r.split(",")[:4]) for r in p.read_text().splitlines()] for p in rows)
    assert a == b and len(a) == 61
    assert [s.converged_at for s in done.seeds] == [s.converged_at for s in whole.seeds]


def test_rig_sensors_are_the_virtual_labs():
    lab = load_config("quanser-ip02").sensors
    for key, value in T.SENSORS["rig"].items():
        want = value if isinstance(value, str) else pytest.approx(value, rel=1e-12)
        assert getattr(lab, key) == want, key


@pytest.mark.parametrize("change, message", [
    ({"randomize": {"B_x": 0.1}}, "randomize: unknown key B_x: allowed m_c"),
    ({"randomize": {"B_c": 1.5}}, f"randomize.B_c = 1.5 {OUT_OF_RANGE} [0, 1)"),
    ({"randomize": {"B_c": [0.1, 0.2]}}, f"randomize.B_c[0] = 0.1 {OUT_OF_RANGE}"),
    ({"delay": -1}, f"delay = -1 {OUT_OF_RANGE}"),
    ({"velocity": "kalman"}, "velocity = 'kalman' is out of range: allowed one of exact"),
    ({"filter_cutoff_hz": 80.0}, f"filter_cutoff_hz = 80 {OUT_OF_RANGE} (0, 50) Hz"),
    ({"tap_angle": 3.0}, f"tap_angle = 3 {OUT_OF_RANGE} [0, 1.5708] rad"),
    ({"reward_x": -1.0}, f"reward_x = -1 {OUT_OF_RANGE}"),
    ({"symmetry": "even"}, "symmetry = 'even' is out of range: allowed one of none, odd"),
    ({"x_noise": math.nan}, "x_noise = nan"),
])
def test_bad_transfer_options_are_one_line(change, message):
    with pytest.raises(PendulabError, match="^TrainConfig:? " + _escape(message)):
        T.TrainConfig(**change).resolved()


def _escape(text: str) -> str:
    import re
    return re.escape(text)


def test_cli_parsers():
    assert parse_randomize("B_c=0.5, K_m=0.1") == {"B_c": 0.5, "K_m": 0.1}
    atlas = parse_randomize("atlas")
    assert atlas["B_c"] == [-0.5, 0.5] and "g" in atlas
    assert parse_angle("14deg", "--tap-angle") == pytest.approx(math.radians(14))
    assert parse_angle("0.2rad", "--tap-angle") == 0.2
    for bad in ("B_q=1", "B_c", "B_c=x", ""):
        with pytest.raises(PendulabError, match="--randomize"):
            parse_randomize(bad)
    with pytest.raises(PendulabError, match="--tap-angle = 'big'"):
        parse_angle("big", "--tap-angle")


@pytest.mark.parametrize("argv, message", [
    (["--randomize", "B_q=1"], "--randomize = 'B_q=1' is out of range: allowed atlas or"),
    (["--sensors", "camera"], "--sensors = 'camera' is out of range: allowed one of none, rig"),
    (["--tap-angle", "100deg"], "--tap-angle = 1.74533 is out of range: allowed [0, 1.5708]"),
    (["--symmetry", "even"], "--symmetry = 'even' is out of range"),
    (["--delay", "1000"], "--delay = 1000 is out of range"),
])
def test_cli_bad_transfer_options(capsys, tmp_path, argv, message):
    from pendulab.cli import main

    code = main(["train", "--out", str(tmp_path / "run"), "--no-progress", *argv])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("pendulab: error: " + message), err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "run").exists()


def test_cli_resume_refuses_transfer_options(capsys, tmp_path):
    from pendulab.cli import main

    (tmp_path / "config.toml").write_text("[train]\n")
    code = main(["train", "--resume", str(tmp_path), "--sensors", "rig"])
    assert code == 2 and "--sensors: --resume continues the run" in capsys.readouterr().err


def test_recipes_are_valid_and_robust_is_documented():
    for name in T.PRESETS:
        T.preset(name).resolved()
    robust = C.kernel_spec(T.preset("robust").resolved()).transfer
    assert robust.taps and robust.shaped and robust.symmetry == "odd" and not robust.sensing
    assert abs(robust.tap_dv - 1.15) < 1e-3  # the energy-calibrated 14 deg push
    assert T.preset("symmetric") == T.preset("paper").replace(symmetry="odd")
    box = {k: [-w, w] for k, w in T.preset("robust").randomize.items()}
    assert box == parse_randomize("atlas")  # the plausible-uncertainty table


def test_plausible_balance_finds_the_worst_corner():
    from pendulab.controllers import constant
    from pendulab.lqr import design
    from pendulab.robustness.plausible import plausible_balance, plausible_corners

    corners = plausible_corners(3, seed=1)
    assert len(corners) == 3 and corners[0]["B_c"] in (-0.5, 0.5)
    assert plausible_corners(3, seed=1) == corners
    good = plausible_balance(design("lab"), corners=3, starts=8, duration=3.0)
    assert good.worst == 1.0 and good.corners == 4
    bad = plausible_balance(constant(0.0), corners=2, starts=8, duration=3.0)
    assert bad.worst == 0.0 and bad.mean == 0.0
    with pytest.raises(PendulabError, match=r"^plausible_balance: corners = -1"):
        plausible_balance(constant(0.0), corners=-1)
