"""pendulab.roa: region-of-attraction criteria, estimates, intervals, chunks, resume, CLI.

What is checked: the paper's success criteria (pendulab.roa.criteria) against recorded
trajectories; Wilson and Clopper-Pearson against published values and their exact
coverage; Newcombe's paired interval against a published value and its coverage; the
estimator recovers known fractions (1, 0, and one derived from the linearity of the LTI
closed loop); the early exit gives the labels of pendulab.roa.criteria.roa_labels;
float32 and float64 labels agree on the paper's box; chunks are pure functions of
(config, seed, index); an interrupted run resumes to the uninterrupted result; the
adaptive scheme is seeded and stays in its neighbourhoods; the command end to end and
its errors; every bad input is one line.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import gammaln
from scipy.stats import binom, qmc

import pendulab  # (enables float64)
from pendulab import lqr, roa, stats
from pendulab.batch import rollout
from pendulab.cli import main
from pendulab.controllers import linear, linear_as_mlp, zero
from pendulab.errors import PendulabError
from pendulab.roa.criteria import ROACriteria, roa_labels
from pendulab.roa.sampling import SOBOL_STREAM, seeded_rng
from pendulab.simulation import simulate
from pendulab.stats import clopper_pearson

#: A neighbourhood of the origin where the lab LQR network succeeds about half the time.
BOX_NEAR = ((-0.2, -1.0, -0.2, -1.0), (0.2, 1.0, 0.2, 1.0))
#: Half-widths of the paper's sampling box D and of BOX_NEAR.
HALF_D = np.array([0.2, 10.0, 0.2, 10.0])
HALF_NEAR = np.array([0.2, 1.0, 0.2, 1.0])


def uniform_box(n: int, half: np.ndarray, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-half, half, (n, 4))


@pytest.fixture(scope="module")
def lqr_lti():
    return lqr.design("lti")


@pytest.fixture(scope="module")
def net():
    """The paper's 4-36-10-1 ReLU shape computing the lab LQR plus small random units."""
    return linear_as_mlp(lqr.design("lab").metadata["K"], seed=0)


@pytest.fixture(scope="module")
def small(lqr_lti, net):
    """Two systems, 2 s runs, 5 chunks of 128 samples (the last one partial)."""
    systems = (roa.System("lqr on lti", "lti", lqr_lti, source="lqr"),
               roa.System("net on lab", "lab", net, source="net.json"))
    return roa.ROAConfig(systems, samples=600, box=BOX_NEAR, duration=2.0, chunk_size=128)


# -- the success criteria ------------------------------------------------------------------
def test_roa_criteria_match_recorded_trajectories(net):
    n, duration = 300, 3.0
    z0 = uniform_box(n, HALF_NEAR, seed=7)
    crit = ROACriteria.for_duration(duration, final_window=1.0)
    assert (crit.n_plant_steps, crit.window_steps, crit.window_start) == (300, 100, 200)
    res = rollout("lab", net, z0, 300, reducer=crit, dtype=jnp.float64)
    tr = simulate("lab", net, z0, duration)
    cart_ok = np.all(np.abs(tr.z[:, :, 0]) <= 0.2, axis=1)
    angle_ok = np.all(np.abs(tr.z[:, tr.t >= duration - 1.0 - 1e-9, 2]) < 0.05, axis=1)
    np.testing.assert_array_equal(res.reduced["cart_ok"], cart_ok)
    np.testing.assert_array_equal(res.reduced["angle_ok"], angle_ok)
    np.testing.assert_array_equal(res.reduced["success"], cart_ok & angle_ok)
    assert 0.1 < cart_ok.mean() < 0.9 and 0.1 < angle_ok.mean() < 0.95  # both outcomes occur


def test_roa_criteria_fail_diverged_states():
    crit = ROACriteria(10, 5)
    z = tuple(jnp.array([0.0, np.nan, 0.3, 0.0]) for _ in range(4))
    carry = crit.init(tuple(jnp.zeros(4) for _ in range(4)))
    out = crit.finalize(crit.update(carry, 7, z, jnp.zeros(4)))
    np.testing.assert_array_equal(out["success"], [True, False, False, True])
    # before the final window the angle does not count, the cart always does
    out = crit.finalize(crit.update(carry, 4, z, jnp.zeros(4)))
    np.testing.assert_array_equal(out["angle_ok"], [True, True, True, True])
    np.testing.assert_array_equal(out["cart_ok"], [True, False, False, True])


@pytest.mark.slow
@pytest.mark.parametrize("half,share", [(HALF_D, (0.02, 0.2)), (HALF_NEAR, (0.2, 0.8))],
                         ids=["paper-box-D", "near-origin"])
def test_float32_gives_float64_roa_labels(net, half, share):
    """The paper's criteria, 40 s, 4,000 initial conditions: float32 and float64 labels
    agree on >= 99.9 % (in practice on all). In D most initial velocities (up to 10 m/s)
    carry the cart past 0.2 m at once, so only ~4 % succeed; the second box has a
    balanced split, so the boundary between the classes is well populated."""
    z0 = uniform_box(4000, half, seed=10)
    lab32 = roa_labels("lab", net, z0, duration=40.0, dtype=jnp.float32)
    lab64 = roa_labels("lab", net, z0, duration=40.0, dtype=jnp.float64)
    assert lab32.dtype == bool and lab32.shape == (4000,)
    assert share[0] < lab64.mean() < share[1], lab64.mean()
    assert np.mean(lab32 == lab64) >= 0.999, int(np.sum(lab32 != lab64))


def test_roa_criteria_validation():
    with pytest.raises(PendulabError, match=r"ROACriteria.for_duration: duration = 1.005 is "
                                            r"out of range: allowed a positive integer "
                                            r"multiple of h"):
        ROACriteria.for_duration(1.005, 0.01)
    with pytest.raises(PendulabError, match=r"ROACriteria.for_duration: h = 0 is out of range"):
        ROACriteria.for_duration(1.0, 0.0)
    with pytest.raises(PendulabError, match=r"ROACriteria: window_steps = 20 is out of range: "
                                            r"allowed an integer in \[0, 10\]"):
        ROACriteria(10, 20)
    with pytest.raises(PendulabError, match=r"ROACriteria: n_plant_steps = 2.5 is out of"):
        ROACriteria(2.5, 1)
    with pytest.raises(PendulabError, match="ROACriteria: x_limit = -1 is out of range"):
        ROACriteria(10, 5, x_limit=-1.0)
    with pytest.raises(PendulabError, match=r"roa_labels: duration = 0.05 is out of range: "
                                            r"allowed a multiple of the control period"):
        roa_labels("lab", linear([1.0, 1.0, -10.0, -1.0]), np.zeros((2, 4)), duration=0.05,
                   final_window=0.01, substeps=2)
    with pytest.raises(PendulabError, match="roa_labels: substeps = 0 is out of range"):
        roa_labels("lab", linear([1.0, 1.0, -10.0, -1.0]), np.zeros((2, 4)), duration=0.05,
                   final_window=0.01, substeps=0)


# -- intervals ---------------------------------------------------------------------------------
# Newcombe (1998), Stat. Med. 17:857, Table II: methods 1 (Clopper-Pearson) and 3 (Wilson).
PUBLISHED = [((81, 263), (0.2553, 0.3662), (0.2527, 0.3676)),
             ((15, 148), (0.0624, 0.1605), (0.0578, 0.1617)),
             ((0, 20), (0.0, 0.1611), (0.0, 0.1684)),
             ((1, 29), (0.0061, 0.1718), (0.0009, 0.1776))]


@pytest.mark.parametrize(("kn", "wilson", "exact"), PUBLISHED)
def test_intervals_match_published_values(kn, wilson, exact):
    np.testing.assert_allclose(stats.interval(*kn, "wilson"), wilson, atol=5e-5)
    np.testing.assert_allclose(stats.interval(*kn, "clopper-pearson"), exact, atol=5e-5)


def test_wilson_formula_matches_scipy():
    from scipy.stats import binomtest

    for n in (1, 7, 50, 1000):
        for k in sorted({0, 1, n // 3, n - 1, n}):
            for conf in (0.9, 0.95, 0.99):
                ref = binomtest(k, n).proportion_ci(confidence_level=conf, method="wilson")
                np.testing.assert_allclose(stats.wilson(k, n, conf), (ref.low, ref.high),
                                           atol=1e-12)
    assert stats.wilson(0, 10)[0] == 0.0 and stats.wilson(10, 10)[1] == 1.0


@pytest.mark.parametrize("n", [20, 100])
def test_interval_coverage(n):
    """Exact coverage P(lo <= p <= hi) = sum_k Binom(k; n, p) [lo_k <= p <= hi_k] on a grid
    of p: Clopper-Pearson never below 95 %, Wilson close to 95 % on average."""
    ps = np.linspace(0.01, 0.99, 99)
    pmf = binom.pmf(np.arange(n + 1)[:, None], n, ps[None, :])
    for method, check in (("clopper-pearson", lambda c: c.min() >= 0.95),
                          ("wilson", lambda c: abs(c.mean() - 0.95) < 0.01 and c.min() > 0.8)):
        ci = np.array([stats.interval(k, n, method) for k in range(n + 1)])
        covered = (ci[:, :1] <= ps[None, :]) & (ps[None, :] <= ci[:, 1:])
        coverage = (pmf * covered).sum(axis=0)
        assert check(coverage), (method, coverage.min(), coverage.mean())


def test_newcombe_paired_published_values():
    # Fagerland, Lydersen & Laake, ch. 8 (Cavo et al. 2012), as tested by the R package
    # contingencytables: estimate -0.0621, 95 % CI -0.1186 to -0.0046.
    d, lo, hi = stats.newcombe_paired(59, 6, 16, 80)
    assert (round(d, 4), round(lo, 4), round(hi, 4)) == (-0.0621, -0.1186, -0.0046)
    # the same labels in the wrong order give the mirrored interval
    d2, lo2, hi2 = stats.newcombe_paired(59, 16, 6, 80)
    np.testing.assert_allclose((d2, lo2, hi2), (-d, -hi, -lo), atol=1e-15)


@pytest.mark.parametrize("probs", [(0.3, 0.1, 0.05, 0.55), (0.5, 0.05, 0.15, 0.3),
                                   (0.1, 0.1, 0.1, 0.7)])
def test_newcombe_paired_coverage(probs):
    """Exact coverage over all 2x2 tables of n = 30 pairs (multinomial)."""
    n = 30
    probs = np.asarray(probs)
    diff = probs[1] - probs[2]
    hit = 0.0
    for a in range(n + 1):
        for b in range(n + 1 - a):
            c = np.arange(n + 1 - a - b)
            d = n - a - b - c
            cells = np.stack([np.full_like(c, a), np.full_like(c, b), c, d])
            logp = (gammaln(n + 1) - gammaln(cells + 1).sum(axis=0)
                    + (cells * np.log(probs)[:, None]).sum(axis=0))
            intervals = (stats.newcombe_paired(a, b, int(ci), int(di))
                         for ci, di in zip(c, d, strict=True))
            inside = [lo <= diff <= hi for _, lo, hi in intervals]
            hit += float(np.exp(logp) @ np.asarray(inside, float))
    assert 0.94 <= hit <= 0.99, hit


def test_paired_difference_uses_the_pairing():
    rng = np.random.default_rng(0)
    x = rng.random(2000) < 0.3
    y = x & (rng.random(2000) < 0.9)  # y succeeds only where x does: strong pairing
    d = roa.paired_difference(x, y, names=("x", "y"))
    assert (d.both, d.first_only, d.second_only) == (int(y.sum()), int((x & ~y).sum()), 0)
    assert d.difference == pytest.approx(x.mean() - y.mean())
    assert d.larger == "x" and 0 < d.ci_low < d.difference < d.ci_high
    # far narrower than the difference of two independent Wilson intervals
    lx, hx = stats.wilson(int(x.sum()), 2000)
    ly, hy = stats.wilson(int(y.sum()), 2000)
    assert d.ci_high - d.ci_low < 0.5 * math.hypot(hx - lx, hy - ly)
    same = roa.paired_difference(x, x, names=("x", "x2"))
    assert same.difference == 0 and same.larger is None


# -- estimates of known fractions ------------------------------------------------------------
def test_known_fractions_one_and_zero(lqr_lti):
    """LQR on the LTI model from a box well inside its region: all succeed; the
    uncontrolled pendulum: none."""
    box = ((-0.02, -0.05, -0.02, -0.05), (0.02, 0.05, 0.02, 0.05))
    systems = (roa.System("lqr", "lti", lqr_lti), roa.System("zero", "lti", zero()),
               roa.System("zero lab", "lab", zero()))
    r = roa.run_study(roa.ROAConfig(systems, samples=500, box=box, chunk_size=256), seed=1)
    one, none, none_lab = r.estimates
    assert (one.successes, none.successes, none_lab.successes) == (500, 0, 0)
    assert one.ci_high == 1.0 and one.ci_low == pytest.approx(0.025 ** (1 / 500))
    assert none.ci_low == 0.0 and none.ci_high == pytest.approx(1 - 0.025 ** (1 / 500))
    assert r.paired[0].larger == "lqr" and r.paired[2].larger is None


def test_recovers_fraction_known_from_linearity():
    """Unsaturated LQR on the LTI model is linear: from z0 = (x0, ~0, ~0, ~0) the cart
    moves as x0 * g(t), so a run succeeds iff |x0| <= b with b = min(0.2 / max|g_x|,
    0.05 / max_window |g_alpha|), read off one simulated unit trajectory. On the box
    x0 in [-0.4, 0.4] the stabilised fraction is 2 b / 0.8."""
    pol = lqr.design("lti", voltage_limit=1e3)
    tr = simulate("lti", pol, [1.0, 0.0, 0.0, 0.0], 40.0, voltage_limit=1e3)
    b = min(0.2 / np.abs(tr.z[:, 0]).max(), 0.05 / np.abs(tr.z[tr.t >= 39 - 1e-9, 2]).max())
    known = 2 * min(b, 0.4) / 0.8
    assert 0.3 < known < 0.6  # half the box is trivially outside (|x0| > 0.2), and more
    box = ((-0.4, -1e-9, -1e-9, -1e-9), (0.4, 1e-9, 1e-9, 1e-9))
    cfg = roa.ROAConfig((roa.System("lqr", "lti", pol),), samples=4000, box=box,
                        voltage_limit=1e3, dtype="float64", chunk_size=4096)
    est = roa.run_study(cfg, seed=3).estimates[0]
    assert est.ci_low <= known <= est.ci_high
    assert abs(est.fraction - known) < 3 * math.sqrt(known * (1 - known) / 4000)


# -- the simulation: early exit and precision --------------------------------------------------
@pytest.fixture(scope="module")
def paper_samples():
    """2,000 samples of the paper's box D and 2,000 of the near box (balanced classes)."""
    d = roa.ROAConfig((roa.System("z", "lab", zero()),), samples=2000)
    near = replace(d, box=BOX_NEAR)
    return np.concatenate([roa.chunk_samples(d, 0, 0), roa.chunk_samples(near, 0, 0)])


@pytest.fixture(scope="module")
def paper_systems(net):
    return (roa.System("lqr on lab", "lab", lqr.design("lab")),
            roa.System("net on lab", "lab", net))


@pytest.fixture(scope="module")
def labels32(paper_systems, paper_samples):
    return roa.evaluate_samples(roa.ROAConfig(paper_systems), paper_samples)


@pytest.mark.slow
def test_early_exit_gives_roa_labels(paper_systems, paper_samples, labels32):
    """40 s, the paper's criteria: the segmented run with dropped trajectories gives
    exactly the labels of pendulab.roa.criteria.roa_labels."""
    cfg = roa.ROAConfig(paper_systems)
    assert cfg.segments() == [100] * 40
    plain = roa.plain_labels(cfg, paper_samples)
    np.testing.assert_array_equal(labels32, plain)
    d, near = labels32[:, :2000], labels32[:, 2000:]
    assert np.all((d.mean(axis=1) > 0.01) & (d.mean(axis=1) < 0.2)), d.mean(axis=1)
    assert np.all((near.mean(axis=1) > 0.2) & (near.mean(axis=1) < 0.8)), near.mean(axis=1)


def test_float32_labels_agree_with_float64(paper_systems, paper_samples, labels32):
    """>= 99.9 % agreement on D and on the near box, for an LQR and a fixed network."""
    lab64 = roa.evaluate_samples(roa.ROAConfig(paper_systems, dtype="float64"), paper_samples)
    agree = np.mean(labels32 == lab64, axis=1)
    assert np.all(agree >= 0.999), agree


def test_segments_and_window():
    cfg = roa.ROAConfig((roa.System("z", "lab", zero()),), duration=2.5, final_window=1.0)
    assert cfg.segments() == [100, 150]  # the remainder joins the last segment
    assert replace(cfg, segment=None).segments() == [250]
    assert replace(cfg, segment=0.2).segments() == [100, 150]  # >= the final window
    assert roa.ROAConfig(cfg.systems, duration=1.0).segments() == [100]


# -- chunks: purity and resume -----------------------------------------------------------------
def test_chunks_are_pure(small):
    a = roa.run_chunk(small, 7, 2)
    b = roa.run_chunk(small, 7, 2)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (2, 128) and a.dtype == bool and 0 < a.mean() < 1
    # the work settings change nothing; another seed or chunk changes the samples
    np.testing.assert_array_equal(a, roa.run_chunk(replace(small, kernel_chunk=128,
                                                           segment=None), 7, 2))
    s = roa.chunk_samples(small, 7, 2)
    assert not np.array_equal(s, roa.chunk_samples(small, 8, 2))
    assert not np.array_equal(s, roa.chunk_samples(small, 7, 1))
    assert [len(roa.chunk_samples(small, 7, k)) for k in range(5)] == [128] * 4 + [88]
    assert np.all((s >= small.low) & (s <= small.high))
    with pytest.raises(PendulabError, match=r"chunk_samples: chunk_index = 5 is out of range: "
                                            r"allowed an integer in \[0, 4\]"):
        roa.run_chunk(small, 7, 5)


def test_sobol_chunks_are_one_sequence(small):
    cfg = replace(small, method="sobol", samples=512)
    joined = np.concatenate([roa.chunk_samples(cfg, 3, k) for k in range(4)])
    ref = qmc.Sobol(4, scramble=True, seed=seeded_rng(3, SOBOL_STREAM)).random(512)
    np.testing.assert_array_equal(joined, cfg.low + (cfg.high - cfg.low) * ref)
    with pytest.raises(PendulabError, match="power of 2"):
        replace(cfg, chunk_size=100)


def test_resume_gives_the_uninterrupted_result(small, tmp_path):
    full = roa.run_study(small, 5, tmp_path / "full", plot=False)
    assert full.complete and full.chunks_loaded == 0
    part = roa.run_study(small, 5, tmp_path / "cut", max_chunks=3, plot=False)
    assert not part.complete and part.chunks_done == 3
    assert not (tmp_path / "cut" / "summary.json").exists()
    (tmp_path / "cut" / "chunks" / "chunk-000001.npz").unlink()  # and one is lost
    done = roa.run_study(small, 5, tmp_path / "cut", plot=False)
    assert done.complete and done.chunks_loaded == 2
    np.testing.assert_array_equal(done.z0, full.z0)
    np.testing.assert_array_equal(done.labels, full.labels)
    assert ((tmp_path / "cut" / "summary.json").read_text()
            == (tmp_path / "full" / "summary.json").read_text())
    # a different study may not reuse the folder
    with pytest.raises(PendulabError, match="holds a different study"):
        roa.run_study(small, 6, tmp_path / "cut", plot=False)
    assert not list((tmp_path / "cut").rglob(".*.tmp"))  # atomic writes


def test_summary_and_samples_files(small, tmp_path):
    r = roa.run_study(small, 5, tmp_path, plot=False)
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["format"] == "pendulab.roa/1" and s["n"] == 600 and s["method"] == "uniform"
    for row, est, lab in zip(s["systems"], r.estimates, r.labels, strict=True):
        assert row["successes"] == int(lab.sum()) == est.successes
        assert row["fraction"] == pytest.approx(lab.mean())
        assert (row["ci_low"], row["ci_high"]) == pytest.approx(
            clopper_pearson(row["successes"], 600))
        assert row["box"]["low"] == list(BOX_NEAR[0]) and row["duration"] == 2.0
        assert row["criteria"] == {"x_limit": 0.2, "alpha_limit": 0.05, "final_window": 1.0}
    pair = s["paired"][0]
    assert pair["both"] == int((r.labels[0] & r.labels[1]).sum())
    assert pair["difference"] == pytest.approx(r.labels[0].mean() - r.labels[1].mean())
    with np.load(tmp_path / "samples.npz") as f:
        np.testing.assert_array_equal(f["labels"], r.labels)
        np.testing.assert_array_equal(f["z0"], r.z0)
        assert list(f["systems"]) == ["lqr on lti", "net on lab"]


# -- the adaptive scheme -------------------------------------------------------------------------
def test_adaptive_is_seeded_and_local(small, tmp_path):
    cfg = replace(small, method="adaptive", samples=900,
                  adaptive=roa.AdaptiveSettings(initial=300, per_round=200, radius0=0.1,
                                                growth=1.5))
    assert cfg.chunk_sizes() == [300, 200, 200, 200]
    a = roa.run_study(cfg, 2)
    b = roa.run_study(cfg, 2, tmp_path, max_chunks=2, plot=False)
    b = roa.run_study(cfg, 2, tmp_path, plot=False)  # resumed after two rounds
    np.testing.assert_array_equal(a.z0, b.z0)
    np.testing.assert_array_equal(a.labels, b.labels)
    assert b.chunks_loaded == 2
    c = roa.run_study(cfg, 3)
    assert not np.array_equal(a.z0, c.z0)
    # every later sample lies in the neighbourhood of a success of an earlier round
    half = (cfg.high - cfg.low) / 2
    for k in (1, 2, 3):
        prior = a.chunk_index < k
        centres = a.z0[prior][a.labels[:, prior].any(axis=0)]
        r = cfg.adaptive.radius(k) * half
        z = a.z0[a.chunk_index == k]
        near = np.all(np.abs(z[:, None, :] - centres[None]) <= r + 1e-12, axis=2).any(axis=1)
        assert near.all() and np.all((z >= cfg.low) & (z <= cfg.high))
    # biased: the fraction of its own samples exceeds the uniform round's, no interval
    for i, e in enumerate(a.estimates):
        assert e.biased and e.ci_low is None and e.interval is None
        assert e.fraction > a.labels[i, a.chunk_index == 0].mean()
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["paper"]["n"] == 80_979 and s["systems"][0]["biased"] is True
    assert [p["successes"] for p in s["paper"]["systems"]] == [26_583, 16_318, 46_178]


# -- the command ---------------------------------------------------------------------------------
def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.slow
def test_command_end_to_end(capsys, tmp_path, net):
    net.save(tmp_path / "net.json")
    out = tmp_path / "roa"
    args = ["roa", "--controller", "lqr", "--model", "lti", "--controller",
            tmp_path / "net.json", "--model", "lab", "--controller", "zero", "--model", "lab",
            "--label", "A", "--label", "B", "--label", "C", "--samples", 300,
            "--chunk-size", 128, "--duration", 2, "--box", "0.2,1,0.2,1", "--seed", 4,
            "--out", out]
    code, stdout, err = run(capsys, *args)
    assert code == 0, err
    assert {p.name for p in out.iterdir()} == {"summary.json", "samples.npz", "roa.png",
                                               "run.json", "chunks", ".pendulab.lock"}
    assert len(list((out / "chunks").glob("chunk-*.npz"))) == 3
    png = (out / "roa.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) < 600_000
    s = json.loads((out / "summary.json").read_text())
    assert [r["label"] for r in s["systems"]] == ["A", "B", "C"]
    assert [r["controller"] for r in s["systems"]] == ["lqr", str(tmp_path / "net.json"),
                                                       "zero"]
    assert s["systems"][2]["successes"] == 0 and s["systems"][0]["successes"] > 0
    assert len(s["paired"]) == 3 and "stable" in stdout and "Newcombe" in stdout
    # the command and the API give the same numbers
    api = roa.run_study(roa.ROAConfig(
        (roa.System("A", "lti", lqr.design("lti")),), samples=300, chunk_size=128,
        duration=2.0, box=BOX_NEAR), seed=4)
    assert api.estimates[0].successes == s["systems"][0]["successes"]
    # the same command again resumes from the chunk files, to the same summary
    code, stdout, err = run(capsys, *args, "--no-progress")
    assert code == 0, err
    assert "resumed: 3 of 3 chunks" in stdout
    assert json.loads((out / "summary.json").read_text()) == s


def test_command_adaptive_reports_the_paper(capsys, tmp_path):
    code, stdout, err = run(capsys, "roa", "--controller", "lqr", "--model", "lti",
                            "--method", "adaptive", "--samples", 400, "--adaptive-initial",
                            200, "--adaptive-round", 100, "--duration", 2, "--box",
                            "0.2,1,0.2,1", "--out", tmp_path, "--no-progress", "--no-plot")
    assert code == 0, err
    assert "biased" in stdout and "paper (adaptive, 80,979 samples" in stdout
    assert not (tmp_path / "roa.png").exists()


@pytest.mark.parametrize(("args", "needle"), [
    (("--box", "0.1,0.1"), "--box: x interval (0.1, 0.1) is empty"),
    (("--box", "0.2,-1,0.2,1"), "--box: x_dot interval (1, -1) is inverted"),
    (("--box", "0.2,0,0.2,10"), "--box: x_dot interval (0, 0) is empty"),
    (("--box", "1,2,3"), "--box = '1,2,3' is out of range: allowed 2 or 4 or 8"),
    (("--duration", 0.5), "--duration = 0.5 is out of range: allowed [1, inf) s (at least "
                          "the final window)"),
    (("--duration", 2, "--final-window", 3), "--duration = 2 is out of range: allowed [3, "),
    (("--duration", 40.005), "--duration = 40.005 is out of range: allowed a positive "
                             "integer multiple of h (0.01 s)"),
    (("--samples", 0), "--samples = 0 is out of range: allowed an integer in [1, 1000000000]"),
    (("--samples", -5), "--samples = -5 is out of range: allowed an integer in [1, "),
    (("--method", "grid"), "--method = 'grid' is out of range: allowed one of uniform, "
                           "sobol, adaptive"),
    (("--interval", "wald"), "--interval = 'wald' is out of range: allowed one of "
                             "clopper-pearson, wilson"),
    (("--confidence", 1.5), "--confidence = 1.5 is out of range: allowed (0, 1)"),
    (("--seed", -1), "--seed = -1 is out of range: allowed an integer >= 0"),
    (("--dtype", "float16"), "--dtype = 'float16' is out of range: allowed one of float32"),
    (("--h", 0), "--h = 0 is out of range: allowed (0, inf) s"),
    (("--x-limit", 0), "--x-limit = 0 is out of range: allowed (0, inf) m"),
    (("--method", "sobol", "--chunk-size", 100), "--chunk-size = 100 is out of range: "
                                                 "allowed a power of 2 with method sobol"),
    (("--label", ""), "--label = '' is out of range: allowed a non-empty string"),
    (("--model", "lab", "--model", "lti", "--model", "lab", "--controller", "zero",
      "--controller", "zero"), "--model: give one --model per --controller"),
    (("--label", "a", "--label", "b"), "--label: give one --label per system"),
    (("--controller", "zero", "--controller", "zero"),
     "--label: label 'zero on lab' is given twice"),
    (("--controller", "{tmp}/missing.json"), "not found"),
    (("--model", "nope"), "model = 'nope' is out of range: allowed one of"),
    (("--out", "{tmp}/file.txt"), "is not a folder"),
    (("--adaptive-growth", 0.5), "--adaptive-growth = 0.5 is out of range: allowed [1, inf)"),
    (("--adaptive-initial", 0), "--adaptive-initial = 0 is out of range: allowed an integer"),
    (("--adaptive-round", 0), "--adaptive-round = 0 is out of range: allowed an integer"),
    (("--adaptive-radius", 0), "--adaptive-radius = 0 is out of range: allowed (0, inf)"),
])
def test_command_errors_are_one_line(capsys, tmp_path, args, needle):
    (tmp_path / "file.txt").write_text("x")
    argv = ["roa", "--out", tmp_path / "out", "--no-progress"]
    if "--controller" not in args:
        argv += ["--controller", "zero"]
    code, _, err = run(capsys, *argv, *(str(a).format(tmp=tmp_path) for a in args))
    assert code == 2, err
    assert err.startswith("pendulab: error: ") and err.count("\n") == 1, err
    assert needle in err and "Traceback" not in err


def test_command_needs_a_controller(capsys, tmp_path):
    code, _, err = run(capsys, "roa", "--out", tmp_path)
    assert code == 2 and "--controller: give at least one" in err


@pytest.mark.parametrize(("kwargs", "needle"), [
    ({"systems": ()}, "ROAConfig: systems = () is out of range: allowed at least one"),
    ({"systems": ("not a system",)}, "ROAConfig: systems entry = <class 'str'> is out of range"),
    ({"samples": 2.5}, "ROAConfig: samples = 2.5 is out of range: allowed an integer in [1, "),
    ({"box": ((0, 0, 0, 0), (1, 1, 1, 1, 1))}, "(low, high)"),
    ({"h": 0.0}, "ROAConfig: h = 0 is out of range: allowed (0, inf) s"),
    ({"duration": 40.005}, "ROAConfig: duration = 40.005 is out of range: allowed a "
                           "positive integer multiple of h"),
    ({"final_window": 1.005}, "ROAConfig: final_window = 1.005 is out of range"),
    ({"substeps": 3}, "ROAConfig: duration = 40 is out of range: allowed a multiple of the "
                      "control period (0.03 s)"),
    ({"substeps": 0}, "ROAConfig: substeps = 0 is out of range: allowed an integer >= 1"),
    ({"dtype": "float16"}, "ROAConfig: dtype = 'float16' is out of range: allowed one of "
                           "float32, float64"),
    ({"method": "grid"}, "ROAConfig: method = 'grid' is out of range"),
    ({"segment": -1.0}, "ROAConfig: segment = -1 is out of range: allowed (0, inf) s"),
    ({"x_limit": 0}, "ROAConfig: x_limit = 0 is out of range: allowed (0, inf) m"),
    ({"alpha_limit": -1}, "ROAConfig: alpha_limit = -1 is out of range: allowed (0, inf) rad"),
    ({"voltage_limit": True}, "ROAConfig: voltage_limit = True is out of range"),
    ({"kernel_chunk": 0}, "ROAConfig: kernel_chunk = 0 is out of range"),
    ({"chunk_size": 0}, "ROAConfig: chunk_size = 0 is out of range"),
    ({"interval": "wald"}, "ROAConfig: interval = 'wald' is out of range"),
    ({"confidence": 1}, "ROAConfig: confidence = 1 is out of range: allowed (0, 1)"),
    ({"adaptive": {"initial": 5}}, "ROAConfig: adaptive = <class 'dict'> is out of range"),
    ({"integrator": "euler"}, "integrator = 'euler' is out of range: allowed one of"),
])
def test_config_errors(kwargs, needle):
    args = {"systems": (roa.System("z", "lab", zero()),), **kwargs}
    with pytest.raises(PendulabError) as info:
        roa.ROAConfig(**args)
    assert needle in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize(("kwargs", "needle"), [
    ({"initial": 0}, "AdaptiveSettings: initial = 0 is out of range: allowed an integer in "
                     "[1, 1000000000]"),
    ({"per_round": 1.5}, "AdaptiveSettings: per_round = 1.5 is out of range"),
    ({"radius0": 0.0}, "AdaptiveSettings: radius0 = 0 is out of range: allowed (0, inf)"),
    ({"growth": 0.5}, "AdaptiveSettings: growth = 0.5 is out of range: allowed [1, inf)"),
    ({"growth": float("nan")}, "AdaptiveSettings: growth = nan is out of range"),
])
def test_adaptive_settings_errors(kwargs, needle):
    with pytest.raises(PendulabError) as info:
        roa.AdaptiveSettings(**kwargs)
    assert needle in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize(("kwargs", "needle"), [
    ({"label": " "}, "System: label = ' ' is out of range: allowed a non-empty string"),
    ({"model": "nope"}, "model = 'nope' is out of range: allowed one of"),
    ({"controller": 3}, "System 'z': controller = <class 'int'> is out of range"),
    ({"params": {"m_c": 1.0}}, "System 'z': params = <class 'dict'> is out of range"),
    ({"params": pendulab.Params(m_c=np.ones(3))}, "System 'z': params batch shape = (3,) is "
                                                  "out of range"),
])
def test_system_errors(kwargs, needle):
    args = {"label": "z", "model": "lab", "controller": zero(), **kwargs}
    with pytest.raises(PendulabError) as info:
        roa.System(**args)
    assert needle in str(info.value) and "\n" not in str(info.value)


def test_study_and_sampler_errors(small):
    for bad in (-1, 1.5, True):
        with pytest.raises(PendulabError, match=f"run_study: seed = {bad} is out of range"):
            roa.run_study(small, bad)
    with pytest.raises(PendulabError, match="run_study: max_chunks = -1 is out of range: "
                                            "allowed an integer >= 0"):
        roa.run_study(small, 0, max_chunks=-1)
    with pytest.raises(PendulabError, match="adaptive rounds depend on earlier rounds"):
        roa.chunk_samples(replace(small, method="adaptive"), 0, 0)
    adaptive = replace(small, method="adaptive")  # rounds of 5000 capped at 600: one round
    with pytest.raises(PendulabError, match="adaptive_round_samples: round_index = 1 is out "
                                            r"of range: allowed an integer in \[0, 0\]"):
        roa.adaptive_round_samples(adaptive, 0, 1, np.zeros((0, 4)))
    with pytest.raises(PendulabError, match=r"evaluate_samples: z0 must be finite initial "
                                            r"states of shape \(m, 4\), got shape \(3, 2\)"):
        roa.evaluate_samples(small, np.zeros((3, 2)))
    with pytest.raises(PendulabError, match="paired_difference: labels must be two non-empty"):
        roa.paired_difference(np.ones(3, bool), np.ones(4, bool))
