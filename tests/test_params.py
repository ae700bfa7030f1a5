"""The plant's parameter schema (optocool_plant.params.PARAMETERS): each parameter is declared once,
and the FMU's variables, its settable masks, the range checks and the host-side setter follow.

The FMU's variable table is the interface other tools and saved states rely on: its value references,
types, units and descriptions are compared with tests/data/fmu_variables_N2_B3.txt (written from the
FMU as it stood before the schema existed; regenerate it only for a deliberate interface change, with
``python tests/test_params.py --write``)."""

from __future__ import annotations

import math
import sys
from dataclasses import replace
from pathlib import Path
from xml.etree.ElementTree import Element

import numpy as np
import pytest

from optocool_plant.params import FOUR_MODE_LINEAR, PARAMETERS, PER_MODE, Param, PlantConfig
from optocool_plant.slave import RUNNING_CORE_HASH, MembraneCavityBase
from optocool_plant.state import parse_state_bytes
from optocool_plant.variables import FMU_PARAMETERS

GOLDEN = Path(__file__).parent / "data" / "fmu_variables_N2_B3.txt"
TYPES = ("Real", "Integer", "Boolean", "String")


def _slave(n: int = 2, b: int = 3, preset: str = "four_mode_linear") -> MembraneCavityBase:
    cls = type("Plant", (MembraneCavityBase,), dict(N_MODES=n, BATCH_SIZE=b, PRESET=preset))
    return cls(instance_name="test", resources=".", visible=False, logger=None)


def _variables(root: Element) -> list[dict]:
    out = []
    for sv in root.find("ModelVariables").findall("ScalarVariable"):
        (typ,) = [c for c in sv if c.tag in TYPES]
        start = typ.get("start", "")
        out.append(
            dict(
                vr=sv.get("valueReference"),
                name=sv.get("name"),
                type=typ.tag,
                causality=sv.get("causality", ""),
                variability=sv.get("variability", ""),
                initial=sv.get("initial", ""),
                unit=typ.get("unit", ""),
                start="<hash>" if sv.get("name") == "core_hash" else start,
                description=sv.get("description", ""),
            )
        )
    return out


def _table(n: int = 2, b: int = 3) -> str:
    rows = _variables(_slave(n, b).to_xml())
    return "".join("\t".join(r.values()) + "\n" for r in rows)


def test_the_fmu_variable_table_is_the_one_before_the_schema():
    got, want = _table().splitlines(), GOLDEN.read_text().splitlines()
    diff = [(i, g, w) for i, (g, w) in enumerate(zip(got, want)) if g != w]
    assert len(got) == len(want) and not diff, diff[:3] or f"{len(got)} variables, golden {len(want)}"


@pytest.mark.parametrize("n, b", [(1, 1), (3, 2)])
def test_each_parameter_is_one_fmu_variable_family_as_declared(n, b):
    inst = _slave(n, b, "membrane")
    by_name = {v["name"]: v for v in _variables(inst.to_xml())}
    fmi_type = {"real": "Real", "per_mode": "Real", "string": "String", "boolean": "Boolean", "integer": "Integer"}
    for key, par in FMU_PARAMETERS.items():
        names = [f"{key}[{j + 1}]" for j in range(n)] if par.fmu == "per_mode" else [key]
        for name in names:
            v = by_name[name]
            assert (v["type"], v["causality"], v["variability"]) == (fmi_type[par.fmu], "parameter", "fixed"), name
            assert v["description"] == par.description, name
            if par.real:
                assert v["unit"] == par.unit, name
    # every parameter is settable before initialisation and during stepping not (FMI 2.0, 4.2.2)
    r, settable_init, settable_step, _ = inst.real_buffers()
    s = inst._slices
    for key, par in FMU_PARAMETERS.items():
        if par.real:
            assert settable_init[s[key]].all() and not settable_step[s[key]].any(), key
    params = sum(1 for v in by_name.values() if v["causality"] == "parameter")
    assert params == sum(n if p.fmu == "per_mode" else 1 for p in FMU_PARAMETERS.values())


def _bad_values(par: Param) -> list:
    """Values outside a parameter's own rule."""
    return {
        "finite": [math.nan, math.inf],
        ">0": [0.0, -1.0, math.nan],
        ">=0": [-1e-9, math.inf],
        "sign": [0.5, 0.0],
        "choice": ["bogus"],
        "int": [par.bounds[0] - 1, par.bounds[1] + 1],
        "": [],
    }[par.rule]


CASES = [(k, bad) for k, par in PARAMETERS.items() for bad in _bad_values(par)]


@pytest.mark.parametrize("key, bad", CASES, ids=[f"{k}={v}" for k, v in CASES])
def test_a_value_outside_its_rule_is_refused_by_the_config_and_by_the_fmu_alike(key, bad):
    par = PARAMETERS[key]
    name = f"{key}[2]" if key in PER_MODE else key
    want = f"{name} = {bad!r}: {par.allowed}"
    value = tuple(1.0 if j != 1 else bad for j in range(4)) if key in PER_MODE else bad
    if key in PER_MODE and key not in ("detect", "g2_sign"):
        value = tuple(getattr(FOUR_MODE_LINEAR, key)[j] if j != 1 else bad for j in range(4))
    with pytest.raises(ValueError) as e:
        replace(FOUR_MODE_LINEAR, **{key: value})
    assert want in str(e.value).split("; ")
    # the FMU: set through its variables, refused at fmi2ExitInitializationMode with the same message
    inst = _slave(4, 1)
    inst.enter_initialization_mode()
    if par.real:
        vr = np.arange(inst._slices[key].start, inst._slices[key].stop)
        inst.set_real(vr, np.atleast_1d(np.asarray(value, float)).tolist())
    else:
        setattr(inst, key, value)
    with pytest.raises(ValueError) as e:
        inst.exit_initialization_mode()
    assert want in str(e.value).removeprefix("invalid parameters: ").split("; ")


def test_constraints_between_parameters_come_after_each_value_is_in_range():
    # gamma_2 >= 2 omega_2 (a constraint) and nbar_1 < 0 (a rule): the rule is reported, alone
    with pytest.raises(ValueError, match=r"^nbar\[1\] = -1.0: must be finite and >= 0$"):
        replace(FOUR_MODE_LINEAR, gamma=(4e-5, 2.0, 5e-5, 2e-5), nbar=(-1.0, 100.0, 100.0, 100.0))
    with pytest.raises(ValueError, match=r"gamma\[2\] = 2.0: must be < 2\*omega\[2\] = 1.6"):
        replace(FOUR_MODE_LINEAR, gamma=(4e-5, 2.0, 5e-5, 2e-5))


def test_from_values_validates_once_and_builds_the_same_config():
    cfg, problems = PlantConfig.from_values(FOUR_MODE_LINEAR.to_dict())
    assert problems == [] and cfg == FOUR_MODE_LINEAR
    cfg, problems = PlantConfig.from_values({**FOUR_MODE_LINEAR.to_dict(), "dt": -1.0})
    assert cfg is None and problems == ["dt = -1.0: must be finite and > 0"]


#: every parameter changed from the four-mode preset in at least one of the two (cavity and two-sided
#: kicks exclude each other)
CHANGED = (
    replace(
        FOUR_MODE_LINEAR,
        omega=(1.0, 0.7, 1.3, 0.5),
        gamma=(1e-4, 2e-4, 3e-4, 4e-4),
        nbar=(10.0, 20.0, 30.0, 40.0),
        coupling="quadratic",
        g=(0.1, 0.2, 0.3, 0.4),
        g2=(2e-8, 3e-8, 4e-8, 5e-8),
        cavity=True,
        kappa=7.0,
        drive_max=5.0,
        dt=0.04,
        integrator="rk4",
        rk4_substeps=3,
        detect=(1.0, 0.5, -0.25, 2.0),
        imprecision=0.1,
        backaction=0.2,
        cross_terms=True,
        g2_sign=(1.0, -1.0, 1.0, -1.0),
    ),
    replace(FOUR_MODE_LINEAR, two_sided=True),
)


def test_every_parameter_differs_somewhere_in_the_setter_cases():
    for key in PARAMETERS:
        assert any(getattr(c, key) != getattr(FOUR_MODE_LINEAR, key) for c in CHANGED), key


@pytest.mark.parametrize("case", range(len(CHANGED)))
def test_the_host_setter_sets_every_parameter(fmu_b1, open_fmu, case):
    """optocool.fmi sets each declared parameter: the FMU's serialised state holds them all."""
    cfg = CHANGED[case]
    inst = open_fmu(fmu_b1)
    inst.set_parameters(cfg, noise_source="off", seed=5)
    inst.initialise(0.0)
    inst.exit_initialisation()
    st = inst.get_state()
    state = parse_state_bytes(inst.serialize_state(st), 4, 1, RUNNING_CORE_HASH)
    inst.free_state(st)
    slave = _slave(4, 1)
    got = {}
    for key, par in PARAMETERS.items():
        if par.real:
            v = state["r"][slave._slices[key]].tolist()
            got[key] = tuple(v) if par.fmu == "per_mode" else v[0]
        else:
            got[key] = state["meta"]["attrs"][key]
    assert PlantConfig(**got) == cfg
    assert (state["meta"]["attrs"]["noise_source"], state["meta"]["attrs"]["seed"]) == ("off", 5)


if __name__ == "__main__" and sys.argv[1:] == ["--write"]:
    GOLDEN.write_text(_table())


@pytest.mark.parametrize(
    "name, plant, words",
    [
        ("membrane", FOUR_MODE_LINEAR, "preset 'membrane' is already registered"),
        ("two words", FOUR_MODE_LINEAR, "preset name 'two words': must be an identifier"),
        ("not_a_plant", {"omega": (1.0,)}, "preset 'not_a_plant': the plant must be a PlantConfig"),
        ("bad_modes", lambda n: FOUR_MODE_LINEAR, "modes = None: must be an integer in [1, 1024]"),
    ],
)
def test_register_preset_refuses_what_is_not_a_new_plant(name, plant, words):
    from optocool_plant import params

    before = (dict(params.PRESETS), dict(params.PRESET_MODES), dict(params.PRESET_FUNCTIONS))
    with pytest.raises(ValueError) as e:
        params.register_preset(name, plant)
    assert str(e.value).startswith(words)
    assert (params.PRESETS, params.PRESET_MODES, params.PRESET_FUNCTIONS) == before  # nothing half-registered
