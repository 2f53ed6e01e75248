"""REINFORCE training (pendulab.train: config, run, checkpoint, chunks, reinforce, gaussian,
returns, policy, log; pendulab.cli.train).

Most tests share one small configuration (horizon 200, threshold 120 over 20 episodes),
so the kernel compiles once; seed 0 converges in it, seed 2 does not within 600 episodes.
The acceptance test trains with the paper preset itself.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pendulab
import pendulab.train as T
from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.models import MODELS, Model, lab_accelerations, register_model
from pendulab.params import Params
from pendulab.simulation import simulate
from pendulab.train import chunks as C
from pendulab.train import gaussian as G
from pendulab.train import reinforce as R
from pendulab.train.returns import discounted_returns

SMALL = T.TrainConfig(model="lab", seeds=(0, 2), horizon=200, window=20, threshold=120.0,
                      max_episodes=600, lr=5e-3, checkpoint_every=100)


def _params(out: Path, cfg: T.TrainConfig):
    state, _, _ = T.load_checkpoint(out / "checkpoint.npz", cfg.resolved())
    return state


def _metrics_rows(out: Path) -> list[tuple]:
    """metrics.csv without the wall-time column (which differs between runs)."""
    rows = (out / "metrics.csv").read_text().splitlines()
    return [tuple(r.split(",")[:4]) for r in rows]


def _same_tree(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b),
                                                     strict=True))


@pytest.fixture(scope="module")
def ref(tmp_path_factory) -> tuple[Path, T.TrainResult]:
    """One uninterrupted run of SMALL (the reference for determinism and resume)."""
    out = tmp_path_factory.mktemp("ref") / "run"
    return out, T.train(SMALL, out)


# -- configuration ---------------------------------------------------------------------------
def test_parse_seeds():
    assert T.parse_seeds("0-3") == (0, 1, 2, 3)
    assert T.parse_seeds("0,3,5") == (0, 3, 5)
    assert T.parse_seeds("0-2,8") == (0, 1, 2, 8)
    assert len(T.parse_seeds("0-4095")) == 4096
    for bad in ("", "a", "3-1", "0,0", "-1", "1-2-3", "2147483648", "0-4096"):
        with pytest.raises(PendulabError, match=r"^--seeds = '.*' is out of range: allowed"):
            T.parse_seeds(bad)


OUT_OF_RANGE = "is out of range: allowed"


@pytest.mark.parametrize("change, message", [
    ({"lr": -1.0}, r"lr = -1 .* \(0, 1e\+12\]"), ({"lr": math.nan}, "lr = nan"),
    ({"gamma": 1.5}, r"gamma = 1.5 .* \[0, 1\]"), ({"window": 0}, "window = 0"),
    ({"max_episodes": 10, "window": 100}, r"window = 100 .* max_episodes = 10\]"),
    ({"seeds": ()}, r"seeds = \(\)"), ({"seeds": (1, 1)}, r"seeds = \[1, 1\]"),
    ({"seeds": (0, True)}, r"seeds\[1\] = True"), ({"seeds": (2**31,)}, r"seeds\[0\]"),
    ({"model": "nope"}, "model = 'nope' .* one of .*lab"), ({"dtype": "float16"}, "dtype"),
    ({"episodes_per_update": 0}, "episodes_per_update = 0"), ({"hidden": (0,)}, r"hidden\[0\]"),
    ({"hidden": ()}, r"hidden = \(\)"), ({"integrator": "euler"}, "integrator = 'euler'"),
    ({"init_low": 0.1, "init_high": 0.0}, r"init_low = 0.1 .* \(-1e\+12, 0\]"),
    ({"horizon": 2.5}, "horizon = 2.5"), ({"b1": 1.0}, r"b1 = 1 .* \[0, 1\)"),
    ({"normalize_returns": 1}, "normalize_returns = 1 .* true or false"),
    ({"params": []}, "params = \\[\\] .* parameter overrides"),
])
def test_bad_config_is_one_line_error(change, message):
    with pytest.raises(PendulabError, match=f"^TrainConfig: {message}") as err:
        T.TrainConfig(**change).resolved()
    assert "\n" not in str(err.value) and OUT_OF_RANGE in str(err.value)


def test_bad_config_values_from_files_and_arguments(tmp_path):
    with pytest.raises(PendulabError, match=f"^TrainConfig params: m_c = -1 {OUT_OF_RANGE}"):
        T.TrainConfig(params={"m_c": -1.0}).resolved()
    with pytest.raises(PendulabError, match=r"^run\.toml: unknown key lrate: allowed model"):
        T.TrainConfig.from_mapping({"lrate": 1e-3}, source="run.toml")
    with pytest.raises(PendulabError, match=rf"^run\.toml: gamma = 2 {OUT_OF_RANGE}"):
        T.TrainConfig.from_mapping({"gamma": 2.0}, source="run.toml")
    with pytest.raises(PendulabError, match=f"^train: devices = 0 {OUT_OF_RANGE}"):
        T.train(SMALL, tmp_path / "run", devices=0)
    assert not (tmp_path / "run").exists()  # checked before the folder is made
    with pytest.raises(PendulabError, match=f"^balance_fraction: n = 0 {OUT_OF_RANGE}"):
        T.balance_fraction(pendulab.zero(), n=0)


def test_paper_preset_is_the_paper():
    p = T.preset("paper").resolved()
    assert (p.hidden, p.h, p.horizon, p.gamma, p.threshold, p.window) == (
        (36, 10), 0.01, 2000, 0.99, 1950.0, 100)
    assert (p.x_threshold, p.alpha_threshold, p.init_low, p.init_high) == (
        0.2, 0.2, -0.08, 0.08)
    assert (p.action_scale, p.integrator) == (10.0, "semi-implicit-euler")
    assert (p.episodes_per_update, p.normalize_returns, p.entropy_coef) == (1, False, 0.0)
    assert T.TrainConfig(model="lti").resolved().lr == T.LEARNING_RATES["lti"]
    with pytest.raises(PendulabError, match=f"^preset: name = 'fast' {OUT_OF_RANGE} one of"):
        T.preset("fast")


# -- the pieces of the kernel ------------------------------------------------------------------
def test_init_like_pytorch_linear():
    layers = G.init_params(3, (4, 36, 10, 2), np.float32)
    assert [W.shape for W, _ in layers] == [(36, 4), (10, 36), (2, 10)]
    for (W, b), fan_in in zip(layers, (4, 36, 10), strict=True):
        bound = 1 / math.sqrt(fan_in)
        for x in (W, b):
            assert np.all(np.abs(x) <= bound)
            assert x.size < 30 or np.abs(x).max() > 0.8 * bound  # uniform, not normal
    other = G.init_params(4, (4, 36, 10, 2), np.float32)
    assert not np.array_equal(layers[0][0], other[0][0])


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_softplus_matches_jax(dtype):
    x = np.concatenate([np.linspace(-60, 60, 24001), [0.0]]).astype(dtype)
    got = np.asarray(jax.jit(G.softplus)(x))
    want = np.asarray(jax.nn.softplus(x.astype(np.float64)))
    assert np.max(np.abs(got - want) / want) < 4 * np.finfo(dtype).eps
    grad = np.asarray(jax.jit(jax.vmap(jax.grad(G.softplus)))(x))
    assert np.max(np.abs(grad - np.asarray(jax.nn.sigmoid(x.astype(np.float64))))) < \
        8 * np.finfo(dtype).eps


def test_discounted_returns():
    r = np.random.default_rng(0).random((57, 3))
    want, acc = np.zeros_like(r), np.zeros(3)
    for t in range(56, -1, -1):
        acc = r[t] + 0.97 * acc
        want[t] = acc
    np.testing.assert_allclose(discounted_returns(jnp.asarray(r), 0.97), want, rtol=1e-13)


def _one_update(cfg: T.TrainConfig, seed: int = 0, zero_noise: bool = False, params=None):
    """Rollout buffers of one update of one seed, as the kernel makes them (with the
    seed's initial network, or ``params``)."""
    cfg = cfg.resolved()
    spec, hp = C.kernel_spec(cfg), C.hyper(cfg)
    physics = R.physics_leaves(Params(**cfg.params), spec.np_dtype)
    state = R.init_state(spec, np.array([seed]))
    if params is not None:
        state = state._replace(params=jax.tree.map(lambda x: np.asarray(x, spec.np_dtype),
                                                   params))
    seeds = jnp.array([seed])
    z0, noise = R.episode_noise(spec, hp, seeds, state.episode)
    if zero_noise:
        noise = jnp.zeros_like(noise)
    out = jax.jit(lambda p, z0, n: R.rollout(spec, hp, p, physics, z0, n,
                                             jnp.ones(1, bool)))(state.params, z0, noise)
    return spec, hp, state, [np.asarray(x) for x in out[:5]]


@pytest.mark.slow
def test_rollout_is_the_envs_dynamics_and_freezes():
    """The kernel's episode equals the native Gymnasium env driven by the same actions:
    same states, same reward (judged on the next state), same end; after the end the
    state is frozen (the stored final state is the env's terminal state)."""
    cfg = SMALL.replace(dtype="float64", horizon=400, seeds=(1,))
    _, _, _, (s, a, ret, z_fin, _) = _one_update(cfg, seed=1)
    s, a, R_ = s[:, 0, 0], a[:, 0, 0], int(ret[0, 0])
    env = gym.make("pendulab/LabCartPole-v0").unwrapped
    obs, _ = env.reset(options={"state": s[0]})
    total, steps = 0.0, 0
    for t in range(400):
        np.testing.assert_allclose(obs, s[t], rtol=1e-9, atol=1e-12)
        obs, reward, terminated, _, _ = env.step(np.array([10 * np.clip(a[t], -1, 1)]))
        total, steps = total + reward, steps + 1
        if terminated:
            break
    assert 0 < R_ < 400 and total == R_ and steps == R_ + 1
    np.testing.assert_allclose(z_fin[0, 0], obs, rtol=1e-9, atol=1e-12)
    assert np.all(np.isfinite(s))


@pytest.mark.slow
@pytest.mark.parametrize("model, integrator, network", [
    ("lab", "semi-implicit-euler", "initial"), ("lti", "rk4", "initial"),
    ("lab", "semi-implicit-euler", "trained")])
def test_rollout_is_the_simulate_closed_loop(ref, model, integrator, network):
    """The kernel's rollout is a deliberate second layout of the control period
    (pendulab.train.reinforce): it computes the closed loop of
    pendulab.simulation.control_step / simulate. With zero noise the action is the mean
    network, i.e. the exported policy; simulate() drives that policy from the same
    initial state, and the states agree over the whole episode, to 1e-12 in float64
    (a seed's initial network, and the trained seed 0 of SMALL)."""
    cfg = SMALL.replace(model=model, integrator=integrator, dtype="float64", horizon=400,
                        seeds=(1,), params={"B_c": 4.0}).resolved()
    trained = jax.tree.map(lambda x: x[:1], _params(ref[0], SMALL).params)
    _, _, state, (s, a, ret, z_fin, _) = _one_update(
        cfg, seed=1, zero_noise=True, params=trained if network == "trained" else None)
    n = min(int(ret[0, 0]) + 1, cfg.horizon)                # steps taken
    assert n > 30
    policy = T.export_policy(cfg, jax.tree.map(lambda x: x[0], state.params), {})
    traj = simulate(model, policy, s[0, 0, 0], n * cfg.h, Params(**cfg.params),
                    h=cfg.h, integrator=integrator, check_finite=False)
    np.testing.assert_allclose(10 * np.clip(a[:n, 0, 0], -1, 1), traj.V[:n], rtol=0,
                               atol=1e-12)
    np.testing.assert_allclose(s[:n, 0, 0], traj.z[:n], rtol=0, atol=1e-12)
    np.testing.assert_allclose(z_fin[0, 0], traj.z[n], rtol=0, atol=1e-12)


@pytest.mark.slow
def test_gradient_is_the_reinforce_gradient():
    """Against a direct transcription of Algorithm 1's loss, -sum_t log pi(a_t|s_t) G_t."""
    cfg = SMALL.replace(dtype="float64", horizon=400)
    spec, hp, state, (s, a, ret, _, _) = _one_update(cfg)
    n = int(ret[0, 0]) + 1                                  # steps taken
    r = np.array([1.0] * (n - 1) + [0.0])                   # the last step left the bounds
    G = np.array([sum(0.99 ** (k - t) * r[k] for k in range(t, n)) for t in range(n)])

    def loss(params):
        h = jnp.asarray(s[:n, 0, 0])
        for i, (W, b) in enumerate(params):
            h = h @ W[0].T + b[0]
            h = jax.nn.relu(h) if i < len(params) - 1 else h
        mean, std = h[:, 0], jax.nn.softplus(h[:, 1]) + cfg.std_floor
        logp = jax.scipy.stats.norm.logpdf(a[:n, 0, 0], mean, std)
        return -jnp.sum(logp * G)

    want = jax.grad(loss)(state.params)
    got = R.reinforce_gradient(spec, hp, state.params, jnp.asarray(s), jnp.asarray(a),
                      jnp.asarray(ret), jnp.ones(1, bool))
    for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-8, atol=1e-10)


# -- training runs ---------------------------------------------------------------------------
def test_outputs(ref):
    out, res = ref
    assert res.status == "complete"
    s0, s2 = res.seeds
    assert s0.converged and s0.converged_at == s0.episodes and s0.running_mean >= 120
    assert not s2.converged and s2.episodes == 600 and s2.policy is None
    assert sorted(p.name for p in out.iterdir()) == [
        ".pendulab.lock", "checkpoint.npz", "checkpoint.prev.npz", "config.toml", "curves.png",
        "metrics.csv", "policy-seed0.json", "summary.json"]
    assert T.load_config(out) == SMALL.resolved()
    assert f'version = "{pendulab.__version__}"' in (out / "config.toml").read_text()
    m = T.read_metrics(out / "metrics.csv")
    assert (out / "metrics.csv").read_text().startswith("seed,episode,return,length,wall_time_s")
    for seed, n in ((0, s0.episodes), (2, 600)):
        ret, length = m[seed]["return"], m[seed]["length"]
        assert np.array_equal(m[seed]["episode"], np.arange(n))
        # the step that leaves the bounds is taken but not rewarded; 200 steps: all are
        assert np.all((ret == length - 1) | ((ret == 200) & (length == 200)))
    assert np.mean(m[0]["return"][-20:]) >= 120
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads((out / "policy-seed0.json").read_text())
    assert data["format"] == "pendulab.policy/1"
    assert (data["output_scale"], data["voltage_limit"]) == (10.0, 10.0)
    assert {k: data["metadata"][k] for k in ("model", "seed", "episodes", "converged")} == {
        "model": "lab", "seed": 0, "episodes": s0.episodes, "converged": True}
    # the file is the deterministic mean network: V = 10 clip(mu(s), -1, 1)
    pol = Policy.load(out / "policy-seed0.json")
    params = jax.tree.map(lambda x: x[0], _params(out, SMALL).params)
    z = np.random.default_rng(1).uniform(-0.2, 0.2, (64, 4))
    h = z
    for i, (W, b) in enumerate(params):
        h = h @ np.asarray(W, float).T + b
        h = np.maximum(h, 0) if i < 2 else h
    np.testing.assert_allclose(pol(z, np), 10 * np.clip(h[:, 0], -1, 1), rtol=1e-12)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "complete" and summary["seeds"][0]["policy"] == "policy-seed0.json"
    with pytest.raises(PendulabError, match="already holds a training run"):
        T.train(SMALL, out)


@pytest.mark.slow
def test_deterministic_and_independent_of_batching(ref, tmp_path):
    """Same config -> same results; a seed's result does not depend on the other seeds,
    the device count or the episodes per compiled call."""
    out, _ = ref
    again = T.train(SMALL, tmp_path / "again")
    assert _metrics_rows(tmp_path / "again") == _metrics_rows(out)
    assert (tmp_path / "again" / "policy-seed0.json").read_text() == \
        (out / "policy-seed0.json").read_text()
    assert [s.converged_at for s in again.seeds] == [s.converged_at for s in ref[1].seeds]
    alone = SMALL.replace(seeds=(2,), updates_per_call=7)
    T.train(alone, tmp_path / "alone", devices=1)
    ref_state, alone_state = _params(out, SMALL), _params(tmp_path / "alone", alone)
    assert _same_tree(jax.tree.map(lambda x: x[1:], ref_state.params), alone_state.params)
    many = SMALL.replace(seeds=(3, 0, 1, 4, 5, 6, 7, 8, 9), max_episodes=200)
    T.train(many, tmp_path / "many")
    short = SMALL.replace(seeds=(0,), max_episodes=200)
    T.train(short, tmp_path / "short", devices=1)
    assert _same_tree(jax.tree.map(lambda x: x[1:2], _params(tmp_path / "many", many).params),
                      _params(tmp_path / "short", short).params)


def test_stop_and_resume_is_identical(ref, tmp_path):
    out, res = ref
    run = tmp_path / "run"
    stopped = T.train(SMALL, run, callback=lambda info: info.calls < 3)
    assert stopped.status == "stopped" and not (run / "policy-seed0.json").exists()
    assert T.read_metrics(run / "metrics.csv")[0]["episode"].max() == 59
    done = T.resume(run)
    assert done.status == "complete"
    assert [s.converged_at for s in done.seeds] == [s.converged_at for s in res.seeds]
    assert _metrics_rows(run) == _metrics_rows(out)
    assert _same_tree(_params(run, SMALL), _params(out, SMALL))
    assert (run / "policy-seed0.json").read_text() == (out / "policy-seed0.json").read_text()
    # resuming a finished run changes nothing; the episode limit can only grow
    assert T.resume(run).seeds[0].converged_at == res.seeds[0].converged_at
    with pytest.raises(PendulabError,
                       match=f"^resume: max_episodes = 100 {OUT_OF_RANGE} an integer >= 600"):
        T.resume(run, max_episodes=100)


def test_bad_run_folders_and_checkpoints(ref, tmp_path):
    ckpt = ref[0] / "checkpoint.npz"
    with pytest.raises(PendulabError, match=r"does not belong to this config\.toml"):
        T.load_checkpoint(ckpt, SMALL.replace(lr=1e-3).resolved())
    (tmp_path / "bad.npz").write_bytes(b"not a checkpoint")
    with pytest.raises(PendulabError, match=r"bad\.npz: unreadable"):
        T.load_checkpoint(tmp_path / "bad.npz", SMALL.resolved())
    with pytest.raises(PendulabError, match=r"missing\.npz: not found"):
        T.load_checkpoint(tmp_path / "missing.npz", SMALL.resolved())
    (tmp_path / "config.toml").write_text("[pendulab]\nversion = '0'\n")
    with pytest.raises(PendulabError, match=r"config\.toml: missing the \[train\] table"):
        T.resume(tmp_path)
    (tmp_path / "config.toml").write_text("[train]\nwindow = 0\n")
    with pytest.raises(PendulabError, match=rf"config\.toml: window = 0 {OUT_OF_RANGE}"):
        T.resume(tmp_path)


@pytest.mark.slow
def test_kill9_and_resume_is_identical(ref, tmp_path):
    """A real crash: kill -9 a training process after its second checkpoint, resume,
    and get exactly the uninterrupted run's results."""
    out, _ = ref
    run = tmp_path / "run"
    script = textwrap.dedent(f"""
        import time, pendulab
        import pendulab.train as T
        cfg = T.TrainConfig(**{SMALL.__dict__!r})
        T.train(cfg, {str(run)!r}, callback=lambda info: time.sleep(0.05))
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], env={**os.environ,
                                                                 "JAX_PLATFORMS": "cpu"})
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            ck = run / "checkpoint.npz"
            if ck.exists() and T.load_checkpoint(ck, SMALL.resolved())[2] >= 10:
                break
            time.sleep(0.02)
        assert proc.poll() is None, "the training process ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not (run / "summary.json").exists()
    T.resume(run)
    assert _metrics_rows(run) == _metrics_rows(out)
    assert (run / "policy-seed0.json").read_text() == (out / "policy-seed0.json").read_text()


@pytest.mark.slow
def test_divergence_stops_without_policy(tmp_path):
    with pytest.raises(T.TrainingDiverged, match=r"non-finite .* in seed 0 at episode \d+") \
            as err:
        T.train(SMALL.replace(lr=1e10), tmp_path / "lr")
    assert "\n" not in str(err.value) and "--lr" in str(err.value)
    assert not list((tmp_path / "lr").glob("policy-*"))
    assert json.loads((tmp_path / "lr" / "summary.json").read_text())["status"] == "diverged"

    def nan_beyond_005(x, x_dot, alpha, alpha_dot, V, p, xp=jnp):
        # lab model, but NaN once |alpha| > 0.05 rad (inside the bounds: a live state)
        x_dd, a_dd = lab_accelerations(x, x_dot, alpha, alpha_dot, V, p, xp)
        return x_dd, a_dd + xp.where(xp.abs(alpha) > 0.05, xp.nan, 0.0)

    register_model(Model("test-nan", nan_beyond_005, "injects NaN"), overwrite=True)
    try:
        with pytest.raises(T.TrainingDiverged, match="non-finite state in seed 0 at episode 0"):
            T.train(SMALL.replace(model="test-nan", seeds=(0, 1)), tmp_path / "nan")
    finally:
        MODELS.pop("test-nan")  # other tests iterate over the registry
    assert not list((tmp_path / "nan").glob("policy-*"))


@pytest.mark.slow
def test_options_beyond_the_paper(tmp_path):
    """Several episodes per update, return normalisation and an entropy bonus train too."""
    cfg = SMALL.replace(episodes_per_update=2, normalize_returns=True, entropy_coef=1e-3,
                        max_episodes=200, seeds=(0,))
    res = T.train(cfg, tmp_path / "run")
    assert res.seeds[0].episodes in (200, res.seeds[0].converged_at)
    m = T.read_metrics(tmp_path / "run" / "metrics.csv")[0]
    assert np.array_equal(m["episode"], np.arange(res.seeds[0].episodes))
    assert len(np.unique(m["return"])) > 10


# -- command line ---------------------------------------------------------------------------
def _cli(capsys, *argv: str) -> tuple[int, str, str]:
    """Run the real command line in-process: one-line errors, exit code 2."""
    from pendulab.cli import main

    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.slow
def test_cli_train_and_resume(ref, capsys, tmp_path):
    out = tmp_path / "cli"
    small = ["--model", "lab", "--seeds", "0,2", "--lr", "5e-3", "--threshold", "120",
             "--window", "20", "--episodes", "300", "--checkpoint-every", "100",
             "--no-progress"]
    code, text, err = _cli(capsys, "train", *small, "--out", str(out))
    assert code == 0, err
    assert "seed 0: converged after" in text and "balances lab for 20 s" in text
    assert "seed 2: not converged after 300 episodes" in text
    cfg = T.load_config(out)
    assert (cfg.seeds, cfg.lr, cfg.max_episodes, cfg.horizon) == ((0, 2), 5e-3, 300, 2000)
    code, text, err = _cli(capsys, "train", "--resume", str(out), "--episodes", "400",
                           "--no-progress")
    assert code == 0, err
    assert "seed 2: not converged after 400 episodes" in text


@pytest.mark.parametrize("argv, expected", [
    (["--seeds", "5-1"], f"--seeds = '5-1' {OUT_OF_RANGE}"),
    (["--seeds", "0-5000"], "at most 4096 seeds"),
    (["--lr", "-1"], f"--lr = -1 {OUT_OF_RANGE}"),
    (["--gamma", "2"], f"--gamma = 2 {OUT_OF_RANGE}"),
    (["--episodes", "0"], f"--episodes = 0 {OUT_OF_RANGE}"),
    (["--window", "700", "--episodes", "600"], "--window = 700 is out of range: allowed an "
                                               "integer in [1, --episodes = 600]"),
    (["--preset", "nope"], f"--preset = 'nope' {OUT_OF_RANGE} one of paper"),
    (["--model", "nope"], f"--model = 'nope' {OUT_OF_RANGE} one of"),
    (["--window", "abc"], "--window"), (["--devices", "0"], f"devices = 0 {OUT_OF_RANGE}"),
    (["--resume", "RUN", "--lr", "1e-3"], "--lr"), (["--resume", "MISSING"], "not found"),
    (["--resume", "RUN", "--episodes", "100"], f"--episodes = 100 {OUT_OF_RANGE} an integer "
                                               ">= 600"),
])
def test_cli_errors_are_one_line(capsys, tmp_path, ref, argv, expected):
    argv = [str(ref[0]) if a == "RUN" else str(tmp_path / "x") if a == "MISSING" else a
            for a in argv]
    if "--resume" not in argv:
        argv += ["--out", str(tmp_path / "o")]
    code, _, err = _cli(capsys, "train", "--no-progress", *argv)
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("pendulab: error:") and expected in err


# -- acceptance --------------------------------------------------------------------------------
@pytest.mark.slow
def test_acceptance_paper_preset_lab(tmp_path):
    """The paper's algorithm on the lab model, exported, then checked by an independent
    simulation of the JSON file: balances 20 s from >= 95 % of 200 random starts.

    Seed 5 is used because it converges early (3396 episodes, ~10 s); the benchmark
    trains 8 seeds (all converge)."""
    res = T.train(T.preset("paper").replace(seeds=(5,)), tmp_path / "run")
    (seed,) = res.seeds
    assert seed.converged and seed.episodes < 20_000
    policy = Policy.load(tmp_path / "run" / "policy-seed5.json")
    assert policy.metadata["model"] == "lab" and policy.layer_sizes == (4, 36, 10, 1)
    assert T.balance_fraction(policy, "lab", n=200, seed=2024) >= 0.95
