"""The identified model (optocool.controllers.identify): a noiseless synthetic record is fitted to
the solver's precision, a thermal FMU record within the resolution 1 / T, and the fitted model is
what the laws are built on."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from optocool_plant.core import Plant, stationary_energy, thermal_state
from optocool_plant.params import preset_plant

from optocool.config import ConfigError
from optocool.controllers import identify as idf
from optocool.loading import load_config


def _synthetic(plant, records=3, steps=3000, seed=5):
    """A record from the core without bath noise (normals None): thermal starts, random levels."""
    rng = np.random.default_rng(seed)
    pl = Plant(plant, records)
    pl.set_state(*thermal_state(rng.standard_normal((records, plant.n_modes, 2)), stationary_energy(plant)))
    levels = np.linspace(0.0, plant.drive_max, 11)
    drive = levels[rng.integers(0, levels.size, (records, steps))]
    Q = np.empty((records, steps + 1))
    Q[:, 0] = pl.observe()[0]
    for k in range(steps):
        pl.step(drive[:, k])
        Q[:, k + 1] = pl.observe()[0]
    return idf.Record(Q=Q, drive=drive, dt=plant.dt)


def test_a_noiseless_record_gives_the_plant_to_the_solvers_precision():
    plant = preset_plant("four_mode_linear")  # omega (1, 0.8, 1.2, 0.6): the labels follow the plant's order
    rec = _synthetic(plant)
    guess = idf.peak_guess(rec, plant.n_modes)
    # the periodogram's peaks lie within the resolution 2 pi / T of the frequencies
    assert np.all(np.abs(np.sort(guess) - np.sort(plant.omega)) < 2 * math.pi / rec.time)
    m = idf.fit(rec, plant)
    np.testing.assert_allclose(m.omega, plant.omega, rtol=1e-6)
    np.testing.assert_allclose(m.gamma, plant.gamma, rtol=1e-4)  # gamma T = 0.006: resolved without noise
    # the drive's response fixes the products c_j g_j exactly (the scale of c needs thermal averages)
    np.testing.assert_allclose(np.multiply(m.g, m.detect), np.multiply(plant.g, plant.detect), rtol=1e-8)
    assert m.rms_residual < 1e-8


def test_regressors_are_the_cores_step():
    """The IIR regressors equal the core's own noise-free steps: a unit coupling, start (1, 0)."""
    one = replace(preset_plant("four_mode_linear").with_modes(1), omega=(0.8,), g=(1.0,))
    rng = np.random.default_rng(0)
    drive = rng.uniform(0, 10, (1, 500))
    Z, X = idf.regressors(one.omega, one.gamma, drive, one.dt)
    pl = Plant(one, 1)
    pl.set_state([[1.0]], [[0.0]])
    qs = [pl.q[0, 0]]
    for k in range(500):
        pl.step(drive[:, k])
        qs.append(pl.q[0, 0])
    # start (1, 0), force -g I = -I: q = Z[:, 0] - X
    np.testing.assert_allclose(np.asarray(qs), Z[:, 0] - X[0, :, 0], rtol=1e-9, atol=1e-9)


def test_a_thermal_fmu_record_within_its_resolution():
    cfg = load_config("four_mode_linear_fast")
    R = 16
    m = idf.identify(cfg, 200.0, records=R)
    T = 200.0
    assert np.all(np.abs(np.subtract(m.omega, cfg.plant.omega)) < 1.0 / T)
    # c_j^2 from R thermal starts: a mean of 2R squared normals, relative SD 1 / sqrt(R) (c: half)
    tol = 4 / (2 * math.sqrt(R))
    np.testing.assert_array_less(np.abs(np.divide(m.detect, np.abs(cfg.plant.detect)) - 1), tol)
    np.testing.assert_array_less(np.abs(np.divide(m.g, cfg.plant.g) - 1), 2 * tol)
    d = m.to_dict(cfg.plant)
    assert d["identified"] and d["record_time"] == pytest.approx(T) and d["records"] == R and d["seed"] == idf.SEED
    model = m.apply(cfg.plant)
    assert model.omega == m.omega and model.detect == m.detect and model.nbar == cfg.plant.nbar
    again = idf.identify(cfg, 200.0, records=R)
    assert again == m  # seeded: the same record, the same fit


def test_bad_identification_settings_are_one_line():
    with pytest.raises(ConfigError, match="record time"):
        idf.Identification(time=-1.0)
    with pytest.raises(ConfigError, match="records"):
        idf.Identification(time=200.0, records=1)
    with pytest.raises(ConfigError, match="only linear coupling"):
        idf.record(load_config("single_mode_parametric"), 10.0, records=2)


def test_an_unresolved_damping_is_built_at_the_records_resolution():
    m = idf.FittedModel(
        omega=(1.0, 0.8), gamma=(1e-8, 0.02), g=(0.3, 0.2), detect=(1.0, 1.0), record_time=200.0, records=4, seed=0,
        rms_residual=0.0,
    )  # fmt: skip
    plant = preset_plant("four_mode_linear").with_modes(2)
    assert m.model_gamma == (1 / 200.0, 0.02) and m.apply(plant).gamma == (1 / 200.0, 0.02)
    assert m.to_dict(plant)["model"]["model_gamma"] == [1 / 200.0, 0.02]
