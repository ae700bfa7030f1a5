"""Evaluation, figures, report and the thermalisation demo (optocool.studies.evaluate/plots/report/thermalization).

Policies are hand-made checkpoints (training is not needed): a bang-bang cold-damping network for
the four-mode task (kick a = 10 when Qdot > 0, else 0; F_j = -g_j a pushes every p_j down) and a
parametric one for the single mode (stiffen the spring, a = 10, when q p > 0: dE/dt = -2 g2 I q p).
Both cool, so the metrics must show a cooling factor well above 1, not just be self-consistent.
"""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest
import torch

from optocool.fmi import FMUError
from optocool.loading import load_config
from optocool.policy import make_policy
from optocool.studies.evaluate import evaluate
from optocool.studies.thermalization import analytic_mean_energy, thermalization
from optocool.training.checkpoint import CheckpointError, save_checkpoint

B = 20  # FMU batch of the evaluation tests
M = 40  # trajectories (two chunks)
STEPS = 4100  # T = 205 > 200, so the t = 200 metric exists and t = 1000 does not


def zeroed_policy(cfg):
    """A policy of the config's shape with every weight and bias zero, and its Linear layers."""
    pol = make_policy(cfg, cfg.obs_dim)
    lin = [m for m in pol.net if isinstance(m, torch.nn.Linear)]
    with torch.no_grad():
        for layer in lin:
            layer.weight.zero_()
            layer.bias.zero_()
    return pol, lin


def bang_bang_policy(cfg):
    """Four modes: argmax = 10 if Qdot > 0 else 0 (Q, Qdot are the observation)."""
    pol, lin = zeroed_policy(cfg)
    with torch.no_grad():
        lin[0].weight[0, 1], lin[0].weight[1, 1] = 10.0, -10.0  # relu(+-Qdot)
        lin[1].weight[0, 0], lin[1].weight[1, 1] = 1.0, 1.0
        lin[2].bias.fill_(-1.0)
        lin[2].weight[10, 0], lin[2].bias[10] = 1.0, 0.0
        lin[2].weight[0, 1], lin[2].bias[0] = 1.0, 0.0
    return pol


def parametric_policy(cfg):
    """One mode: argmax = 10 if q * qdot > 0 (|q + p| > |q - p|) else 0."""
    pol, lin = zeroed_policy(cfg)
    with torch.no_grad():
        lin[0].weight[:4] = torch.tensor([[1.0, 1.0], [-1.0, -1.0], [1.0, -1.0], [-1.0, 1.0]]) * 10
        lin[1].weight[0, 0] = lin[1].weight[0, 1] = 1.0  # |q + p|
        lin[1].weight[1, 2] = lin[1].weight[1, 3] = 1.0  # |q - p|
        lin[2].bias.fill_(-1.0)
        lin[2].weight[10, 0], lin[2].weight[10, 1], lin[2].bias[10] = 1.0, -1.0, 0.0
        lin[2].bias[0] = 0.0
    return pol


def make_run(run_dir, cfg, policy, history=None):
    save_checkpoint(
        run_dir / "checkpoint.pt",
        {
            "config": cfg.to_dict(),
            "epoch": 7,
            "policy": policy.state_dict(),
            "optimizer": {},
            "return_baseline": {"sum": 0.0, "count": 0},
            "rng": {},
            "history": history or [],
        },
    )
    return run_dir


def png_size(path) -> tuple[int, int]:
    with open(path, "rb") as f:
        head = f.read(24)
    assert head[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    return struct.unpack(">II", head[16:24])


def png_spread(path) -> float:
    """Standard deviation of the grey levels: a blank or near-blank image is ~0."""
    import matplotlib.image as mpimg

    img = mpimg.imread(path)[..., :3].mean(-1)
    return float(img.std())


@pytest.fixture(scope="module")
def four_mode_run(build_fmu, tmp_path_factory):
    cfg = load_config("four_mode_linear")
    run = make_run(tmp_path_factory.mktemp("run4"), cfg, bang_bang_policy(cfg))
    with open(run / "learning_curve.csv", "w") as f:
        f.write("epoch,mean_return,std_return,mean_final_energy\n")
        for e in range(1, 31):
            f.write(f"{e},{100 * (1 - math.exp(-e / 8)):.4f},{10 + e / 3:.4f},{400 * math.exp(-e / 10):.4f}\n")
    fmu = build_fmu("four_mode_linear", B)
    metrics = evaluate(run, trajectories=M, steps=STEPS, batch=B, progress=False, fmu_path=fmu)
    return cfg, run, metrics


@pytest.fixture(scope="module")
def single_mode_run(build_fmu, tmp_path_factory):
    cfg = load_config("single_mode_parametric")
    run = make_run(tmp_path_factory.mktemp("run1"), cfg, parametric_policy(cfg))
    fmu = build_fmu("single_mode_parametric", B)
    metrics = evaluate(run, trajectories=M, steps=1000, batch=B, progress=False, fmu_path=fmu)
    return cfg, run, metrics


def _energies(qp):
    return 0.5 * (qp[..., 0] ** 2 + qp[..., 1] ** 2)


def test_metrics_recomputed_from_saved_trajectories(four_mode_run):
    cfg, run, m = four_mode_run
    z = np.load(run / "eval_trajectories.npz")
    assert z["initial"].shape == z["final"].shape == (M, 4, 2)
    for key in ("initial", "final"):
        e = _energies(z[key])  # (M, 4)
        mean = e.sum(0) / M
        se = np.sqrt(((e - mean) ** 2).sum(0) / (M - 1) / M)
        np.testing.assert_allclose(m[key]["per_mode"], mean, rtol=1e-12)
        np.testing.assert_allclose(m[key]["per_mode_se"], se, rtol=1e-10)
        tot = e.sum(1)
        assert m[key]["total"] == pytest.approx(tot.mean(), rel=1e-12)
        assert m[key]["total_se"] == pytest.approx(tot.std(ddof=1) / math.sqrt(M), rel=1e-10)
    # the recorded curve (energies read from the FMU's outputs) ends at the saved final state
    c = m["curve"]
    assert c["times"][0] == 0.0 and c["times"][-1] == pytest.approx(STEPS * cfg.plant.dt)
    assert c["mean_total"][-1] == pytest.approx(m["final"]["total"], rel=1e-9)
    assert c["mean_total"][0] == pytest.approx(m["initial"]["total"], rel=1e-9)
    np.testing.assert_allclose(np.array(c["mean_per_mode"])[:, -1], m["final"]["per_mode"], rtol=1e-9)
    np.testing.assert_allclose(z["mean_total"], c["mean_total"], rtol=1e-12)
    # t = 200 from the curve, t = 1000 beyond the horizon
    i = int(np.argmin(np.abs(np.array(c["times"]) - 200.0)))
    assert m["energy_at"]["200"]["time"] == pytest.approx(200.0)
    assert m["energy_at"]["200"]["total"] == pytest.approx(c["mean_total"][i], rel=1e-12)
    assert m["energy_at"]["1000"] is None
    s = m["settings"]
    assert (s["trajectories"], s["steps"], s["greedy"], s["seed"], s["batch"]) == (M, STEPS, True, cfg.eval.seed, B)
    assert s["wall_time_s"] > 0 and s["checkpoint_epoch"] == 7
    assert json.loads((run / "metrics.json").read_text()) == m


def test_cooling_factor_and_its_uncertainty_by_hand(four_mode_run):
    cfg, run, m = four_mode_run
    z = np.load(run / "eval_trajectories.npz")
    e0, ef = _energies(z["initial"]), _energies(z["final"])

    def by_hand(x, y):
        mx, my = x.mean(), y.mean()
        vx = ((x - mx) ** 2).sum() / (M - 1)
        vy = ((y - my) ** 2).sum() / (M - 1)
        cxy = ((x - mx) * (y - my)).sum() / (M - 1)
        c = mx / my
        return c, c * math.sqrt(vx / (M * mx**2) + vy / (M * my**2) - 2 * cxy / (M * mx * my))

    c, s = by_hand(e0.sum(1), ef.sum(1))
    assert m["cooling_factor"] == pytest.approx(c, rel=1e-12)
    assert m["cooling_factor_se"] == pytest.approx(s, rel=1e-9)
    for j in range(4):
        cj, sj = by_hand(e0[:, j], ef[:, j])
        assert m["cooling_factor_per_mode"][j] == pytest.approx(cj, rel=1e-12)
        assert m["cooling_factor_per_mode_se"][j] == pytest.approx(sj, rel=1e-9)
    # the bang-bang policy cools, the collective signal reaching all four modes
    assert m["cooling_factor"] > 1 + 5 * m["cooling_factor_se"]
    assert m["final"]["total"] < 0.5 * m["initial"]["total"]
    # the test set is thermal: initial mean total within 5 SE of sum(nbar + 1/2)
    assert abs(m["initial"]["total"] - 402.0) < 5 * m["initial"]["total_se"]


def test_single_mode_parametric_evaluation(single_mode_run):
    cfg, run, m = single_mode_run
    assert m["n_modes"] == 1 and m["settings"]["steps"] == 1000
    assert m["cooling_factor"] > 1 + 5 * m["cooling_factor_se"]
    z = np.load(run / "eval_trajectories.npz")
    a = z["example_actions"]
    assert a.shape == (1000, 2) and set(np.unique(a)) <= {0, 10}
    # the policy's rule on the recorded trajectory: a_t = 10 exactly when q_t p_t > 0
    q, p = z["example_q"][:-1, :, 0], z["example_p"][:-1, :, 0]
    np.testing.assert_array_equal(a == 10, q * p > 0)
    assert png_size(run / "figures" / "fig2.png") == (16 * 110, 13 * 110)
    assert png_spread(run / "figures" / "fig2.png") > 0.05


def test_figures_written_and_not_blank(four_mode_run):
    cfg, run, m = four_mode_run
    fig = run / "figures"
    assert png_size(fig / "fig3.png") == (17 * 110, 19 * 110)
    assert (fig / "fig3.png").stat().st_size > 150_000
    assert png_spread(fig / "fig3.png") > 0.05
    for letter in "abcdefg":
        p = fig / f"fig3{letter}.png"
        assert p.stat().st_size > 15_000, p
        w, h = png_size(p)
        assert w > 300 and h > 300
        assert png_spread(p) > 0.03, p
    assert png_size(fig / "fig_a1e.png") == (7 * 110, 6 * 110)


def test_report_has_numbers_and_figures(four_mode_run):
    cfg, run, m = four_mode_run
    text = (run / "report.md").read_text()
    assert f"{m['cooling_factor']:.4g} ± {m['cooling_factor_se']:.2g}" in text
    assert f"{m['final']['total']:.4g} ± {m['final']['total_se']:.2g}" in text
    assert "![fig3](figures/fig3.png)" in text and "figures/fig_a1e.png" in text
    assert f"optocool evaluate {run} --trajectories {M} --steps {STEPS} --batch {B}" in text
    # the physical limits beside the result (metrics.json and the report)
    lim = m["limits"]
    assert 0 < lim["full_state"]["total"] < lim["observation"]["total"] < m["final"]["total"]
    ratio = m["final"]["total"] / lim["observation"]["total"]
    assert f"observation-limited bound (collective) {lim['observation']['total']:.4g} quanta" in text
    assert (f"{100 * (ratio - 1):.0f} % above" if ratio < 10 else f"{ratio:.3g}x") in text


def test_titles_name_the_preset_and_the_number_of_modes(four_mode_run, single_mode_run):
    """issue 31 friction 7: a 16-mode membrane run was titled "four_mode_linear_fast, preset membrane"
    (the config's name first): the report's and the comparison's titles name the plant that ran."""
    from optocool.config import plant_label
    from optocool.studies.compare import markdown

    for (_, run, _), want in zip(
        (four_mode_run, single_mode_run),
        (
            "four_mode_linear, 4 modes (config four_mode_linear)",
            "single_mode_parametric, 1 mode (config single_mode_parametric)",
        ),
    ):
        assert (run / "report.md").read_text().splitlines()[0] == f"# Evaluation of `{run.name}`: {want}"
    assert plant_label("membrane", 16) == "membrane, 16 modes" and plant_label("membrane", None) == "membrane"
    committed = (
        Path(__file__).resolve().parents[1] / "docs" / "results" / "compare_four_mode_linear" / "comparison.json"
    )
    out = json.loads(committed.read_text())
    assert (
        markdown(out).splitlines()[0] == "# Controller comparison: four_mode_linear, 4 modes (config four_mode_linear)"
    )
    out.update(preset="membrane", omega=[1.0] * 16, config="four_mode_linear_fast")
    assert markdown(out).splitlines()[0] == "# Controller comparison: membrane, 16 modes (config four_mode_linear_fast)"


def test_report_without_learning_curve(single_mode_run):
    cfg, run, m = single_mode_run
    text = (run / "report.md").read_text()
    assert "No learning curve: `learning_curve.csv` is not in the run folder" in text
    assert f"energy-balance bound {m['limits']['parametric']['total']:.4g} quanta" in text
    assert not (run / "figures" / "fig_a1e.png").exists()


def test_missing_or_mismatched_checkpoint(tmp_path, build_fmu):
    with pytest.raises(CheckpointError, match="run folder not found"):
        evaluate(tmp_path / "nope", progress=False)
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match=r"checkpoint not found: .*checkpoint\.pt \(train first"):
        evaluate(tmp_path / "empty", progress=False)
    cfg = load_config("four_mode_linear")
    other = make_policy(load_config("single_mode_parametric"), 2)  # (60, 60) hidden, config says (100, 100)
    run = make_run(tmp_path / "bad", cfg, other)
    with pytest.raises(CheckpointError, match="policy weights do not fit the stored config"):
        evaluate(run, progress=False)
    run = make_run(tmp_path / "ok", cfg, bang_bang_policy(cfg))
    with pytest.raises(FMUError, match="FMU not found: .*build-fmu --preset four_mode_linear --batch 20"):
        evaluate(run, trajectories=40, batch=20, steps=10, fmu_path=tmp_path / "missing.fmu", progress=False)
    from optocool.config import ConfigError

    with pytest.raises(ConfigError, match="batch = 30: must be >= 1 and divide trajectories = 40"):
        evaluate(run, trajectories=40, batch=30, steps=10, progress=False)


def test_thermalization_follows_the_analytic_law(build_fmu, tmp_path):
    cfg = load_config("thermalization")
    n_traj, gamma = 1000, cfg.plant.gamma[0]
    fmu = build_fmu("thermalization", n_traj)
    s = thermalization(
        cfg, tmp_path, trajectories=n_traj, t_end=2.0 / gamma, h=50.0, initial_energy=0.0, progress=False, fmu_path=fmu
    )
    c = s["curve"]
    t, mean, se = (np.array(c[k]) for k in ("times", "mean", "se"))
    assert t[-1] == pytest.approx(2.0 / gamma) and len(t) == 1001
    assert mean[0] == 0.0  # everything starts at the origin
    paper = (100 + 0.5) * (1 - np.exp(-gamma * t[1:]))  # the paper's law for E_0 = 0
    np.testing.assert_allclose(np.array(c["analytic"])[1:], paper, rtol=1e-12)
    assert np.all(np.abs(mean[1:] - paper) < 5 * se[1:]), np.max(np.abs(mean[1:] - paper) / se[1:])
    # not a trivially wide tolerance: the SE is ~3% of the mean (1/sqrt(1000) for an exponential law)
    assert np.all(se[100:] / mean[100:] < 0.04)
    # the ensemble does heat up: at gamma t = 2 it is far from 0 and from nbar + 1/2
    assert mean[-1] > 70
    assert s["ks_pvalue"] > 1e-3
    assert s["max_abs_analytic_minus_exact"] < 1e-3
    # checkpoints carry consistent z-scores
    for r in s["checkpoints"][1:]:
        assert r["analytic"] == pytest.approx(analytic_mean_energy(r["time"], gamma, 100.0), rel=1e-12)
        assert r["z"] == pytest.approx((r["mean"] - r["analytic"]) / r["se"], rel=1e-9)
    assert json.loads((tmp_path / "thermalization.json").read_text())["trajectories"] == n_traj
    assert png_size(tmp_path / "fig_a1.png") == (13 * 110, int(10.5 * 110))
    assert png_spread(tmp_path / "fig_a1.png") > 0.05
    assert "| 25000 |" in (tmp_path / "report.md").read_text()


def test_parallel_evaluation_is_bit_identical_to_the_serial_one(build_fmu):
    """eval.workers = 2: the chunks run in two processes (their own FMU instances); every sum,
    state and count equals the serial rollout's bit for bit."""
    from optocool.controllers.baselines import ColdDamping
    from optocool.rollout import PolicyController, rollout

    cfg = load_config("four_mode_linear")
    fmu = build_fmu("four_mode_linear", B)
    pol = bang_bang_policy(cfg)
    for ctrl in (lambda: PolicyController(pol), lambda: ColdDamping(cfg, gain=0.5)):
        kw = dict(trajectories=3 * B, steps=60, batch=B, seed=7, record_every=20, fmu_path=fmu, progress=False)
        one = rollout(cfg, ctrl(), workers=1, **kw)
        two = rollout(cfg, ctrl(), workers=2, **kw)
        for k, v in one.__dict__.items():
            if isinstance(v, np.ndarray):
                assert np.array_equal(v, getattr(two, k)), k
        assert one.mean_total[-1] < one.mean_total[0]  # it did control something
    with pytest.raises(ValueError, match="deterministic"):
        rollout(cfg, PolicyController(pol, readout="sample"), workers=2, **kw)


def test_report_states_the_readout_and_the_runs_overrides(build_fmu, tmp_path):
    """issue 22.5: report.md said "greedy (argmax)" for every readout, and its Reproduce command left
    out the run's --set overrides. The command it prints now rebuilds the run's config exactly."""
    import shlex

    cfg = load_config("four_mode_linear", ["train.epochs=3", "eval.readout=mean", "policy.obs_scale=2.5"])
    run = make_run(tmp_path / "run", cfg, bang_bang_policy(cfg))
    (run / "config.json").write_text(json.dumps(cfg.to_dict()))
    evaluate(run, trajectories=B, steps=10, batch=B, progress=False, fmu_path=build_fmu("four_mode_linear", B))
    text = (run / "report.md").read_text()
    assert "(mean readout)" in text and "argmax" not in text
    train_line = next(line for line in text.splitlines() if line.startswith("optocool train"))
    words = shlex.split(train_line.split("#")[0])
    assert words[2] == "four_mode_linear"
    sets = [words[i + 1] for i, w in enumerate(words) if w == "--set"]
    assert len(sets) == 3 and load_config("four_mode_linear", sets) == cfg
    assert f"optocool evaluate {run} --trajectories {B} --steps 10 --batch {B} --readout mean" in text


def test_nested_progress_bars_leave_no_escape_codes_in_a_log(build_fmu, capsys):
    """issue 22.12: a rollout's bar inside another bar moved the cursor (ESC [A) in non-terminal logs."""
    from optocool.controllers.baselines import NoFeedback
    from optocool.progress import tqdm
    from optocool.rollout import rollout

    cfg = load_config("four_mode_linear")
    fmu = build_fmu("four_mode_linear", B)
    for _ in tqdm(range(2), desc="outer"):
        rollout(cfg, NoFeedback(cfg), B, 30, B, seed=0, fmu_path=fmu, progress=True)
    err = capsys.readouterr().err
    assert "outer: 100%" in err and "\x1b[A" not in err
    rollout(cfg, NoFeedback(cfg), B, 30, B, seed=0, fmu_path=fmu, progress=True)  # alone, it draws
    assert "evaluate no feedback" in capsys.readouterr().err
