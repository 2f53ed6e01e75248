"""The PPO baseline (pendulab.baselines): config checks, the exact conversion of SB3's
deterministic actor into pendulab.policy/1, a tiny training run's files, and the one-line
message without the sb3 extra."""

from __future__ import annotations

import csv
import importlib
import json
import subprocess
import sys

import numpy as np
import pytest

from pendulab.baselines import PPOConfig, policy_from_sb3, require_sb3, train_ppo
from pendulab.baselines.ppo import EpisodeLog, make_agent
from pendulab.baselines.sb3_policy import INSTALL_SB3
from pendulab.controllers import Policy
from pendulab.errors import PendulabError

#: A small agent (fast to build) with the baseline's shapes.
TINY = PPOConfig(n_envs=2, n_steps=64, batch_size=64, n_epochs=1, total_timesteps=2048)


# -- without SB3 ---------------------------------------------------------------------------
def test_the_package_imports_without_sb3_or_torch():
    code = ("import sys, pendulab.baselines; "
            "print('stable_baselines3' in sys.modules, 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["False", "False"]


def test_missing_sb3_is_one_line_saying_how_to_install(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)  # import raises ImportError
    with pytest.raises(PendulabError) as err:
        train_ppo(TINY, tmp_path / "run")
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("train_ppo needs Stable-Baselines3")
    assert msg.endswith(INSTALL_SB3)
    assert INSTALL_SB3 == 'pip install torch==2.13.0 && pip install -e ".[sb3]"'
    assert not (tmp_path / "run").exists()  # nothing written
    with pytest.raises(PendulabError, match="ppo needs Stable"):
        require_sb3("ppo")


# -- the configuration -------------------------------------------------------------------------
@pytest.mark.parametrize(("changes", "message"), [
    ({"gamma": 1.5}, "PPOConfig: gamma = 1.5 is out of range: allowed [0, 1]"),
    ({"model": "nope"}, "PPOConfig: model = 'nope' is out of range: allowed one of "),
    ({"seeds": (0, 0)}, "PPOConfig: seeds = [0, 0] is out of range: allowed a non-empty "
                        "list of at most 4096 distinct integers"),
    ({"seeds": ()}, "PPOConfig: seeds = [] is out of range"),
    ({"net_arch": (36, 0)}, "PPOConfig: net_arch[1] = 0 is out of range: allowed an "
                            "integer in [1, 4096]"),
    ({"batch_size": 4096}, "PPOConfig: batch_size = 4096 is out of range: allowed an "
                           "integer in [2, 2048]"),
    ({"learning_rate": 0.0}, "PPOConfig: learning_rate = 0 is out of range: allowed (0, 1]"),
    ({"total_timesteps": 1.5}, "PPOConfig: total_timesteps = 1.5 is out of range"),
    ({"normalize_obs": 1}, "PPOConfig: normalize_obs = 1 is out of range: allowed true or "
                           "false"),
    ({"voltage_limit": -1.0}, "PPOConfig: voltage_limit = -1 is out of range: allowed "
                              "(0, 1e+12] V"),
    ({"params": {"nope": 1.0}}, "PPOConfig params"),
])
def test_config_errors_are_one_line(changes, message):
    with pytest.raises(PendulabError) as err:
        PPOConfig().replace(**changes).resolved()
    assert "\n" not in str(err.value)
    assert str(err.value).startswith(message)


def test_config_round_trips_through_its_table():
    cfg = PPOConfig(seeds=(3, 1), net_arch=(8,)).resolved()
    assert PPOConfig.from_mapping(cfg.to_dict()) == cfg
    with pytest.raises(PendulabError, match="unknown key lr"):
        PPOConfig.from_mapping({"lr": 1e-3})


def test_the_threshold_is_the_mean_of_the_last_window_returns():
    log = EpisodeLog(seed=4, window=3, threshold=10.0)
    assert [log.episode(r, 1, 10 * k) for k, r in enumerate([20, 0, 0, 10, 20])] == \
        [True, True, True, True, False]
    assert (log.converged_at, log.timesteps_at, log.running_mean) == (5, 40, 10.0)
    assert [r[:4] for r in log.rows[:2]] == [(4, 0, 20.0, 1), (4, 1, 0.0, 1)]


# -- with SB3 ------------------------------------------------------------------------------------
def _random_agent(cfg: PPOConfig, seed: int = 0):
    """An agent with random weights (SB3's init makes the mean ~0.01 x the input) and
    random normalisation statistics, so the check sees every term."""
    pytest.importorskip("stable_baselines3")
    import torch

    model, venv = make_agent(cfg, seed)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.policy.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype) * 0.5)
    if cfg.normalize_obs:
        rng = np.random.default_rng(seed)
        venv.obs_rms.mean = rng.normal(0, 0.05, 4)
        venv.obs_rms.var = rng.uniform(1e-3, 2.0, 4) ** 2
    return model, venv


@pytest.mark.parametrize("normalize_obs", [True, False])
def test_the_converted_policy_is_sb3s_deterministic_actor(normalize_obs):
    model, venv = _random_agent(TINY.replace(normalize_obs=normalize_obs))
    pol = policy_from_sb3(model, venv if normalize_obs else None, voltage_limit=10.0)
    z = np.random.default_rng(1).normal(0, [0.15, 0.8, 0.15, 2.0], (2000, 4))
    obs = venv.normalize_obs(z) if normalize_obs else z
    a, _ = model.predict(obs, deterministic=True)
    want = 10.0 * a[:, 0].astype(np.float64)
    got = np.asarray(pol(z, np))
    assert 0.2 < np.mean(np.abs(want) == 10.0) < 0.9  # both the clip and the inside seen
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-5)
    # and exactly (float64 rounding) against SB3's actor run in float64
    import copy

    import torch

    actor = copy.deepcopy(model.policy).double()
    zn = (z - venv.obs_rms.mean) / np.sqrt(venv.obs_rms.var + venv.epsilon) \
        if normalize_obs else z
    with torch.no_grad():
        mean = actor.action_net(actor.mlp_extractor.forward_actor(torch.as_tensor(zn)))
    np.testing.assert_allclose(got, 10.0 * np.clip(mean.numpy()[:, 0], -1, 1), rtol=0,
                               atol=1e-11)
    assert pol.layer_sizes == (4, 36, 10, 1) and pol.activations == ("relu", "relu", "none")
    assert (pol.output_scale, pol.voltage_limit) == (10.0, 10.0)


def test_an_asymmetric_action_space_and_a_finite_obs_clip():
    pytest.importorskip("stable_baselines3")
    import torch
    from gymnasium import spaces
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from pendulab.baselines.ppo import make_env

    class Shifted:  # the env with actions in [0, 4]: V = 5 (a - 2)
        def __new__(cls):
            from gymnasium.wrappers import RescaleAction

            env = make_env(PPOConfig()).env  # the env in volts
            return RescaleAction(env, np.float32([0.0]), np.float32([4.0]))

    venv = VecNormalize(DummyVecEnv([Shifted]), clip_obs=10.0)
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, device="cpu", seed=0,
                policy_kwargs={"activation_fn": torch.nn.ReLU, "net_arch": [16]})
    with torch.no_grad():
        model.policy.action_net.weight.mul_(300.0)  # outputs reach both ends of [0, 4]
    with pytest.raises(PendulabError, match=r"vec_normalize.clip_obs = 10 is out of range"):
        policy_from_sb3(model, venv)
    pol = policy_from_sb3(model, venv, ignore_obs_clip=True)
    assert isinstance(model.action_space, spaces.Box)
    z = np.random.default_rng(2).normal(0, 0.1, (200, 4))
    a, _ = model.predict(venv.normalize_obs(z), deterministic=True)
    assert 0.1 < np.mean((a == 0.0) | (a == 4.0)) < 0.9  # both ends and the inside seen
    np.testing.assert_allclose(pol(z, np), 5.0 * (a[:, 0] - 2.0), atol=2e-5)


def test_a_tiny_training_run_writes_its_files(tmp_path):
    pytest.importorskip("stable_baselines3")
    cfg = TINY.replace(seeds=(0, 5), threshold=15.0, window=5)
    res = train_ppo(cfg, tmp_path / "run")
    out = tmp_path / "run"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "complete"
    assert [s["seed"] for s in summary["seeds"]] == [0, 5]
    with open(out / "metrics.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["seed", "episode", "return", "length", "wall_time_s"]
    assert (out / "metrics.csv").read_bytes().count(b"\r\n") == len(rows)  # csv's line ends
    for s, entry in zip(res.seeds, summary["seeds"], strict=True):
        assert entry["episodes"] == s.episodes == sum(r[0] == str(s.seed) for r in rows[1:])
        assert s.timesteps <= cfg.total_timesteps + cfg.rollout_size
        pol = Policy.load(out / f"policy-seed{s.seed}.json")
        assert pol.metadata["converged"] == s.converged and pol.metadata["seed"] == s.seed
        assert np.isfinite(pol.scalar([0.01, 0, 0.02, 0]))
        assert (out / f"ppo-seed{s.seed}.zip").stat().st_size > 0
        if s.converged:  # an easy threshold: reached within the first episodes
            assert s.converged_at >= cfg.window and s.wall_time_to_threshold_s > 0
    with pytest.raises(PendulabError, match="holds a run already"):
        train_ppo(cfg, out)
    # the saved agent and statistics reproduce the policy file
    from stable_baselines3 import PPO

    from pendulab._internal.io import read_npz

    model = PPO.load(out / "ppo-seed5.zip", device="cpu")
    stats = read_npz(out / "obs-norm-seed5.npz")
    venv = type("Stats", (), {"norm_obs": True, "clip_obs": np.inf,
                              "epsilon": float(stats["epsilon"]),
                              "obs_rms": type("R", (), {"mean": stats["mean"],
                                                        "var": stats["var"]})()})()
    again = policy_from_sb3(model, venv)
    assert again.to_dict()["layers"] == Policy.load(out / "policy-seed5.json").to_dict()["layers"]


def test_require_sb3_returns_the_module():
    pytest.importorskip("stable_baselines3")
    assert require_sb3("x") is importlib.import_module("stable_baselines3")
