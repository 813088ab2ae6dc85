"""Dispersion files: truncated normal and log-normal distributions, correlations (Cholesky), Latin hypercube."""

from __future__ import annotations

import dataclasses
import math
import textwrap

import numpy as np
import pytest
from scipy import stats

from csisynth.batch.dispersion import (
    Sampling,
    draw,
    load_dispersion_file,
    parse_dispersion,
    run_seeds,
    samples,
)

N = 4000


def resolved(ds, nominals):
    return [dataclasses.replace(d, nominal=v) for d, v in zip(ds, nominals)]


@pytest.mark.parametrize(
    "spec,nominal,dist",
    [
        ("x=truncnormal:2:7:13", 10.0, stats.truncnorm(-1.5, 1.5, loc=10.0, scale=2.0)),
        ("x=truncnormal:10%:95:150", 100.0, stats.truncnorm(-0.5, 5.0, loc=100.0, scale=10.0)),
        ("x=lognormal:0.3", 5.0, stats.lognorm(0.3, scale=5.0)),
    ],
    ids=["truncnormal", "truncnormal%", "lognormal"],
)
def test_new_distributions_follow_the_spec(spec, nominal, dist):
    (d,) = resolved([parse_dispersion(spec)], [nominal])
    x = np.array([draw([d], s)["x"] for s in run_seeds(5, N)])
    # p < 1e-3 would reject a correct sampler one seed in a thousand; the seed is fixed
    assert stats.kstest(x, dist.cdf).pvalue > 1e-3
    lo, hi = dist.support()
    assert lo <= x.min() and x.max() <= hi
    # the mean within 4 standard errors
    assert abs(x.mean() - dist.mean()) < 4 * dist.std() / math.sqrt(N)


def write(tmp_path, text):
    path = tmp_path / "dispersions.toml"
    path.write_text(textwrap.dedent(text))
    return path


FILE = """
    [dispersions]
    a = "normal:1"
    b = "normal:2"
    c = "uniform:0:1"
    d = "lognormal:0.5"
    [correlation]
    labels = ["a", "b", "c", "d"]
    matrix = [[1.0, 0.6, -0.3, 0.0], [0.6, 1.0, 0.0, 0.4], [-0.3, 0.0, 1.0, 0.0], [0.0, 0.4, 0.0, 1.0]]
"""


def test_correlated_samples_reproduce_the_matrix_within_sampling_error(tmp_path):
    dispersions, sampling = load_dispersion_file(write(tmp_path, FILE))
    ds = resolved(dispersions, [0.0, 10.0, 0.5, 2.0])
    rows = samples(ds, sampling, seed=3, runs=N)
    x = {label: np.array([r[label] for r in rows]) for label in "abcd"}
    # normal marginals: the Pearson correlation is the matrix's; its sampling standard error is
    # (1 - rho^2) / sqrt(N - 1) (large N): 4 of them fail a correct sampler one seed in ~1e4
    r = np.corrcoef(x["a"], x["b"])[0, 1]
    assert abs(r - 0.6) < 4 * (1 - 0.6**2) / math.sqrt(N - 1)
    # a normal and a uniform, a normal and a log-normal: the rank correlation of a Gaussian copula,
    # (6 / pi) arcsin(rho / 2); Spearman's standard error is at most about 1 / sqrt(N - 1), 4 of them
    # (0.06) is loose, so the scores behind the values are checked against rho as well
    for u, v, rho in (("a", "c", -0.3), ("b", "d", 0.4)):
        spearman = stats.spearmanr(x[u], x[v]).statistic
        assert abs(spearman - 6 / math.pi * math.asin(rho / 2)) < 4 / math.sqrt(N - 1), (u, v)
    # the scores behind the non-normal values (inverting each transform) have the Pearson correlation
    zc, zd = stats.norm.ppf(x["c"]), np.log(x["d"] / 2.0) / 0.5
    for z, w, rho in ((x["a"], zc, -0.3), ((x["b"] - 10) / 2, zd, 0.4)):
        assert abs(np.corrcoef(z, w)[0, 1] - rho) < 4 * (1 - rho**2) / math.sqrt(N - 1)
    assert abs(np.corrcoef(x["a"], x["d"])[0, 1]) < 4 / math.sqrt(N - 1)  # uncorrelated pairs stay so


def test_a_correlated_run_depends_only_on_the_seed_and_its_index(tmp_path):
    dispersions, sampling = load_dispersion_file(write(tmp_path, FILE))
    ds = resolved(dispersions, [0.0, 10.0, 0.5, 2.0])
    assert samples(ds, sampling, seed=9, runs=50)[17] == samples(ds, sampling, seed=9, runs=20)[17]
    assert samples(ds, sampling, seed=9, runs=20)[17] == draw(ds, run_seeds(9, 18)[17], sampling)
    assert samples(ds, sampling, seed=9, runs=20)[17] != samples(ds, sampling, seed=10, runs=20)[17]


def test_latin_hypercube_puts_one_run_in_each_stratum(tmp_path):
    path = write(tmp_path, 'sampling = "latin-hypercube"\n' + textwrap.dedent(FILE))
    dispersions, sampling = load_dispersion_file(path)
    ds = resolved(dispersions, [0.0, 10.0, 0.5, 2.0])
    runs = 200
    rows = samples(ds, sampling, seed=1, runs=runs)
    a = np.array([r["a"] for r in rows])
    # the first score is not mixed by the (lower-triangular) Cholesky factor: exactly one run in each
    # of the 200 equally likely intervals of N(0, 1)
    assert sorted(np.floor(stats.norm.cdf(a) * runs).astype(int).tolist()) == list(range(runs))
    # the others are: their correlation still comes out
    b = np.array([r["b"] for r in rows])
    assert abs(np.corrcoef(a, b)[0, 1] - 0.6) < 4 * (1 - 0.6**2) / math.sqrt(runs - 1)
    assert samples(ds, sampling, seed=1, runs=runs) == rows  # reproducible


BAD = [
    ('sampling = "sobol"\n[dispersions]\na = "normal:1"', "sampling: 'sobol' is not one of random, latin-hypercube"),
    ("[dispersions]", "dispersions: a table of LABEL"),
    ("[dispersions]\na = 3", 'dispersions.a: give the distribution as a string, e.g. "normal:2%"'),
    ('[dispersions]\na = "gauss:1"', "dispersions 'a=gauss:1': DIST must be normal:SIGMA"),
    ('[dispersions]\na = "truncnormal:1:3:2"', "LO must be below HI"),
    ('[dispersions]\na = "lognormal:5%"', "DIST must be"),
    ('[dispersions]\na = "normal:1"\n[correlation]\nlabels = ["a", "z"]\nmatrix = [[1, 0], [0, 1]]', "'z' is not in"),
    (
        '[dispersions]\na = "normal:1"\nb = "normal:1"\n[correlation]\nlabels = ["a", "b"]\nmatrix = [[1, 0.5]]',
        "a 2 x 2",
    ),
    (
        '[dispersions]\na = "normal:1"\nb = "normal:1"\n[correlation]\nlabels = ["a", "b"]\n'
        "matrix = [[1, 0.5], [0.4, 1]]",
        "symmetric",
    ),
    (
        '[dispersions]\na = "normal:1"\nb = "normal:1"\nc = "normal:1"\n[correlation]\nlabels = ["a", "b", "c"]\n'
        "matrix = [[1, 0.9, -0.9], [0.9, 1, 0.9], [-0.9, 0.9, 1]]",
        "not positive definite",
    ),
    ("[dispersions\n", "not TOML"),
    ('seed = 3\n[dispersions]\na = "normal:1"', "seed: unknown key"),
]


@pytest.mark.parametrize("text,message", BAD, ids=[m for _, m in BAD])
def test_bad_dispersion_files_are_one_line_naming_the_file(tmp_path, text, message):
    path = tmp_path / "d.toml"
    path.write_text(text)
    with pytest.raises(Exception) as exc:
        load_dispersion_file(path)
    assert type(exc.value).__name__ == "ScenarioError"
    assert str(exc.value).startswith(f"{path}: ") and "\n" not in str(exc.value) and message in str(exc.value)


def test_independent_scores_are_the_default_sampling():
    assert Sampling().correlation(["a", "b"]).tolist() == [[1.0, 0.0], [0.0, 1.0]]
