"""`gyroid mcmc`: sampler against analytic posteriors, the paper preset, the gauge ridge, the CLI."""

import json
import math

import numpy as np
import pytest
from scipy import integrate, stats

from gyroid import mcmc
from gyroid.cli import main
from gyroid.fitting import fit_turntable
from gyroid.priors import Prior, parse_prior, prior_tree


@pytest.mark.parametrize("text,ref", [
    ("normal(0.6, 0.03)", stats.norm(0.6, 0.03)),
    ("lognormal(0.2, 0.5)", stats.lognorm(0.5, scale=math.exp(0.2))),
    ("uniform(-1, 2)", stats.uniform(-1, 3)),
    ("halfnormal(2)", stats.halfnorm(scale=2)),
])
def test_prior_densities_match_scipy_and_normalise(text, ref):
    p = parse_prior(text)
    x = ref.ppf(np.linspace(0.01, 0.99, 25))
    np.testing.assert_allclose(np.asarray(p.logpdf(x)), ref.logpdf(x), rtol=1e-10, atol=1e-10)
    lo, hi = ref.ppf(1e-12), ref.ppf(1 - 1e-12)
    total, _ = integrate.quad(lambda v: math.exp(float(p.logpdf(np.float64(v)))), lo, hi, limit=200)
    assert total == pytest.approx(1.0, abs=1e-6)


def test_linear_gaussian_posterior_is_sampled_exactly():
    """y = Xβ + ε with a Gaussian prior: the conjugate posterior is known in closed form."""
    import jax
    import jax.numpy as jnp

    g = np.random.default_rng(0)
    X = np.column_stack([np.ones(40), np.linspace(-1, 1, 40), np.linspace(-1, 1, 40) ** 2])
    beta, sigma = np.array([1.0, -2.0, 0.5]), 0.3
    y = X @ beta + sigma * g.standard_normal(40)
    mu0, s0 = np.array([0.0, 0.0, 1.0]), np.array([2.0, 2.0, 0.2])
    priors = [Prior("normal", float(m), float(s)) for m, s in zip(mu0, s0)]
    cov = np.linalg.inv(X.T @ X / sigma**2 + np.diag(1 / s0**2))
    mean = cov @ (X.T @ y / sigma**2 + mu0 / s0**2)

    @jax.jit
    @jax.vmap
    def logp(b):
        r = (jnp.asarray(y) - jnp.asarray(X) @ b) / sigma
        return -0.5 * r @ r + sum(p.logpdf(b[i]) for i, p in enumerate(priors))

    x0 = mean + 0.01 * g.standard_normal((24, 3))
    chain, lp, acc, _ = mcmc.run_ensemble(lambda x: np.asarray(logp(jnp.asarray(x))), x0, 6000, seed=1)
    import emcee

    tau = emcee.autocorr.integrated_time(chain, tol=0)
    burn, thin = int(3 * tau.max()), int(math.ceil(tau.max()))
    flat = chain[burn:].reshape(-1, 3)
    sd = np.sqrt(np.diag(cov))
    assert np.all(np.abs(flat.mean(0) - mean) < 0.05 * np.abs(mean))
    assert np.all(np.abs(flat.mean(0) - mean) < 0.1 * sd)
    np.testing.assert_allclose(flat.std(0), sd, rtol=0.05)
    indep = chain[burn::thin].reshape(-1, 3)
    for i in range(3):
        assert stats.kstest((indep[:, i] - mean[i]) / sd[i], "norm").pvalue > 0.01
    assert 0.2 < (acc / len(chain)).mean() < 0.8


@pytest.fixture(scope="module")
def paper_fit(paper_plateaus):
    return fit_turntable(paper_plateaus, {"k": 0.6}, latitude_deg=50.45)


def test_paper_theta_b_posterior(paper_plateaus, paper_fit):
    post = mcmc.summarize(mcmc.sample(paper_plateaus, paper_fit, prior_tree({}, {"k": 0.6}), n_steps=3000, seed=2))
    th = post.samples["theta_b_deg"]
    assert abs(np.median(th) - 28.075) < 0.01
    assert np.std(th) == pytest.approx(paper_fit.derived_stderr["theta_b_deg"], rel=0.2)
    assert post.ess["theta_b_deg"] > 400
    assert post.samples["k"].std() < 1e-12 and post.tau["k"] is None  # fixed


def test_gauge_ridge_follows_the_k_prior(paper_plateaus, paper_fit):
    """The data say nothing about k: its posterior is its 5 % prior, and D_x spreads by the same factor."""
    post = mcmc.summarize(mcmc.sample(paper_plateaus, paper_fit, prior_tree({"k": Prior("normal", 0.6, 0.03)}),
                                      n_steps=3000, seed=3))
    k, dx = post.samples["k"], post.samples["D_x"]
    assert k.mean() == pytest.approx(0.6, abs=0.006) and k.std() == pytest.approx(0.03, rel=0.15)
    assert np.std(k * dx) / np.mean(k * dx) < 1e-4         # the product stays pinned by the data
    assert dx.std() / dx.mean() == pytest.approx(k.std() / k.mean(), rel=0.2)
    assert np.corrcoef(k, dx)[0, 1] < -0.99                 # the ridge: D_x ∝ 1/k


@pytest.fixture(scope="module")
def small_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("mc") / "small.csv"
    assert main(["synth", "turntable", "--out", str(path), "--seed", "7", "--sample-rate-hz", "25",
                 "--theta-step-deg", "9", "--quiet"]) == 0
    return path


def _run(log, out, *extra):
    return main(["mcmc", str(log), "--out", str(out), "--latitude-deg", "50.45", "--quiet", *extra])


def test_cli_outputs_determinism_and_resume(tmp_path, small_log, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    assert _run(small_log, a, "--steps", "400", "--seed", "5", "--prior", "k=normal(0.6,0.03)") == 0
    assert _run(small_log, b, "--steps", "400", "--seed", "5", "--prior", "k=normal(0.6,0.03)", "--no-plots") == 0
    da, db = (json.loads((d / "posterior.json").read_text()) for d in (a, b))
    for d in (da, db):
        d["sampler"].pop("timings_s")
    assert da["derived"] == db["derived"] and da["parameters"] == db["parameters"]
    for name in ("posterior.json", "chain.npz", "corner_parameters.png", "corner_derived.png", "trace.png"):
        assert (a / name).stat().st_size > 0
    d = da["derived"]["theta_b_deg"]
    assert set(d) >= {"mean", "sd", "median", "q2.5", "q16", "q84", "q97.5", "tau_steps", "ess", "unit"}
    assert 0.2 < da["sampler"]["acceptance_fraction"] < 0.8
    assert any("shorter than 50" in w for w in da["sampler"]["warnings"])
    assert "WARNING: chain of 400 steps" in capsys.readouterr().err
    assert _run(small_log, b, "--steps", "300", "--seed", "5", "--prior", "k=normal(0.6,0.03)", "--no-plots",
                "--resume") == 0
    assert json.loads((b / "posterior.json").read_text())["sampler"]["steps"] == 700
    # resuming with other priors is refused
    assert _run(small_log, b, "--steps", "10", "--resume", "--no-plots") == 2


def test_unpinned_gauge_reports_products_only(tmp_path, small_log):
    assert _run(small_log, tmp_path, "--steps", "300", "--no-plots") == 0
    doc = json.loads((tmp_path / "posterior.json").read_text())
    assert all(v is None for v in doc["parameters"].values())
    assert doc["products"]["k_D_x"]["sd"] > 0


@pytest.mark.parametrize("args,words", [
    (["--prior", "q=normal(0,1)"], "unknown parameter"),
    (["--prior", "k=normal(0.6,-1)"], "sigma must be > 0"),
    (["--prior", "k=gauss(0.6,1)"], "expected one of"),
    (["--prior", "k=uniform(2,1)"], "lo < hi"),
])
def test_bad_prior_on_the_command_line(tmp_path, small_log, capsys, args, words):
    code = _run(small_log, tmp_path / "o", *args)
    assert code == 2 and words in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("content,line,words", [
    ('[priors]\nk = "normal(0.6, 0.03)"\nD_x = normal(1, 2)\n', 3, "malformed TOML"),
    ('[priors]\nk = "normal(0.6, 0.03)"\nfoo = "flat"\n', 3, "unknown parameter 'foo'"),
    ('[priors]\n\nk = "halfnormal(-2)"\n', 3, "sigma must be > 0"),
    ('[priors]\nk = 0.6\n', 2, "expected a string"),
])
def test_bad_prior_file(tmp_path, small_log, capsys, content, line, words):
    f = tmp_path / "priors.toml"
    f.write_text(content)
    assert _run(small_log, tmp_path / "o", "--priors", str(f)) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"{f}:{line}: ") and words in err, err
    assert not (tmp_path / "o").exists()


def test_stored_samples_feed_the_robust_schedule(tmp_path, small_log, capsys):
    """chain.npz holds coefficient samples for every run; `gyroid schedule --robust` averages over them."""
    from gyroid.io import csv_text, read_posterior_devices
    from gyroid.model import theta_b_deg

    post = tmp_path / "post"
    assert _run(small_log, post, "--steps", "400", "--no-plots") == 0
    devs = read_posterior_devices(post)
    tb = np.array([float(theta_b_deg(d.products(25.0))) for d in devs])
    summary = json.loads((post / "posterior.json").read_text())["derived"]["theta_b_deg"]
    assert np.median(tb) == pytest.approx(summary["median"], abs=0.5 * summary["sd"])
    fit = tmp_path / "fit"
    assert main(["fit", str(small_log), "--out", str(fit), "--latitude-deg", "50.45", "--no-plots", "--quiet"]) == 0
    prof = tmp_path / "T.csv"
    prof.write_text(csv_text({"time_s": np.linspace(0, 100, 20), "temperature_c": np.full(20, 25.0)}))
    out = tmp_path / "rob"
    assert main(["schedule", "--model", str(fit), "--temperature-profile", str(prof), "--out", str(out), "--robust",
                 str(post), "--scenarios", "32", "--static", "--quiet"]) == 0
    doc = json.loads((out / "static.json").read_text())
    assert doc["settings"]["scenarios"] == 32
    # no disturbance: the scenario optimum sits inside the posterior of θ_B (the noise term barely moves it)
    assert np.percentile(tb, 1) < doc["overall_theta_deg"] < np.percentile(tb, 99)
    capsys.readouterr()
