"""The FMU's variables: which there are, in which value-reference order, and their table.

Each Real variable lives in one flat float64 buffer indexed by its value reference (the slave's
``_r``), block by block in :data:`REAL_LAYOUT` order; the string / integer / boolean variables follow
in :data:`OTHER_LAYOUT` order. A plant parameter's variable comes from its declaration
(:data:`optocool_plant.params.PARAMETERS`), the slave's own parameters from :data:`OWN_PARAMETERS`,
its inputs and outputs from :func:`own_reals`; the order derives from these declarations
(:func:`layout`). A variable added later takes a new generation (``Param.generation``) and goes
last, so the value references of the older ones stay (tests/test_params.py compares the table with
a stored one).
"""

from __future__ import annotations

import math

import numpy as np
from pythonfmu.enums import Fmi2Causality, Fmi2Initial, Fmi2Variability
from pythonfmu.variables import Integer, Real, String

from . import core
from .params import INITIAL_STATES, NOISE_SOURCES, PARAMETERS, Param, PlantConfig

UNITS = {
    "omega_1": "frequency or rate in units of the first mode's frequency omega_1",
    "1/omega_1": "time in units of 1/omega_1",
    "quanta": "energy in quanta (hbar omega_j)",
    "1": "dimensionless",
    "intensity": "drive / intensity units (free space: I = drive; cavity: drive = input amplitude)",
}


#: the slave's own parameters (the plant's are :data:`optocool_plant.params.PARAMETERS`)
OWN_PARAMETERS = {
    "noise_source": Param(
        fmu="string",
        rule="choice",
        choices=NOISE_SOURCES,
        description=f"one of {NOISE_SOURCES}: inputs xi, internal PCG64(seed), or no noise",
    ),
    "initial_state": Param(
        fmu="string",
        rule="choice",
        choices=INITIAL_STATES,
        description=f"one of {INITIAL_STATES}: start values of q, p, alpha or thermal draw from the internal source",
    ),
    "seed": Param(fmu="integer", generation=5, description="seed of the internal PCG64 noise source"),
    "noise_seed": Param(
        fmu="real",
        rule="finite",
        description="Real-valued seed of the internal source for hosts that set only Reals: 0 = PCG64(seed); "
        "any other finite value x: PCG64(SeedSequence([seed, float64 bits of x]))",
    ),
}
#: the start values of the slave's own parameters (the plant's are its preset's)
OWN_STARTS = {"noise_source": "internal", "initial_state": "start", "seed": 0, "noise_seed": 0.0}
#: every parameter of the FMU: the plant's, then the slave's own
FMU_PARAMETERS: dict[str, Param] = {**PARAMETERS, **OWN_PARAMETERS}
#: the build-time constants, after the parameters (the last of the non-Real variables): type, description
CONSTANTS = {
    "n_modes": (Integer, "number of modes N (build-time)"),
    "batch_size": (Integer, "trajectories per instance B (build-time)"),
    "core_hash": (String, "hash of the physics sources this FMU was built from"),
}
#: the generation (:attr:`optocool_plant.params.Param.generation`) of the slave's inputs and outputs
#: added after the first: the detector's
OWN_REAL_GENERATIONS = {"xi_y": 3, "xi_F": 3, "y": 3}


def family(prefix: str, *dims: int) -> tuple[str, tuple[int, ...]]:
    """A family of structured names, ``prefix[i,j,...]`` (1-based) over ``dims``: (prefix, dims)."""
    return prefix, tuple(int(d) for d in dims)


def family_name(prefix: str, dims: tuple[int, ...], i: int) -> str:
    """The i-th (C order) name of the family (prefix, dims); a scalar (dims ()) is ``prefix``."""
    if not dims:
        return prefix
    idx = np.unravel_index(i, dims)
    return f"{prefix}[{','.join(str(int(k) + 1) for k in idx)}]"


def own_reals(N: int, B: int) -> dict[str, tuple]:
    """The inputs and outputs: key -> ((prefix, dims), start, causality, variability, initial, unit,
    description). State outputs (initial exact) are settable start values; the others calculated."""
    I, O, cont = Fmi2Causality.input, Fmi2Causality.output, Fmi2Variability.continuous
    ex, calc = Fmi2Initial.exact, Fmi2Initial.calculated
    return {
        "drive": (
            family("drive", B),
            0.0,
            I,
            cont,
            None,
            "intensity",
            "drive held over the step: intensity (free space) or cavity input amplitude",
        ),
        "xi": (
            family("xi", B, N, 2),
            0.0,
            I,
            cont,
            None,
            "1",
            "standard-normal noise input for the step (used when noise_source = 'input')",
        ),
        "q": (family("q", B, N), 0.0, O, cont, ex, "1", "mode position quadrature q_j (settable start)"),
        "p": (family("p", B, N), 0.0, O, cont, ex, "1", "mode momentum quadrature p_j (settable start)"),
        "alpha": (family("alpha", B), 0.0, O, cont, ex, "1", "cavity amplitude alpha (settable start)"),
        "Q": (family("Q", B), 0.0, O, cont, calc, "1", "collective position Q = sum_j q_j"),
        "Qdot": (family("Qdot", B), 0.0, O, cont, calc, "omega_1", "collective velocity Qdot = sum_j w_j p_j"),
        "energy": (family("energy", B, N), 0.0, O, cont, calc, "quanta", "mode energy E_j = (q_j^2 + p_j^2)/2"),
        "energy_total": (family("energy_total", B), 0.0, O, cont, calc, "quanta", "sum_j E_j"),
        "intensity": (
            family("intensity", B),
            0.0,
            O,
            cont,
            calc,
            "intensity",
            "intensity I acting on the membrane at the end of the step",
        ),
        "xi_y": (
            family("xi_y", B),
            0.0,
            I,
            cont,
            None,
            "1",
            "standard normal of the detector's imprecision noise in the signal y after the step (noise_source = 'input')",
        ),
        "xi_F": (
            family("xi_F", B, core.BACKACTION_NORMALS),
            0.0,
            I,
            cont,
            None,
            "1",
            "standard normals of the detector's backaction noise over the step (noise_source = 'input')",
        ),
        "y": (
            family("y", B),
            0.0,
            O,
            cont,
            calc,
            "1",
            "detector signal y = Q + sqrt(imprecision/dt) xi_y, Q = sum_j c_j q_j",
        ),
    }


def layout(real: bool) -> tuple[str, ...]:
    """The Real (``real``) or the other variables' keys in value-reference order, derived from the
    declarations: generation by generation (:attr:`optocool_plant.params.Param.generation`), in each
    the plant's parameters in :class:`~optocool_plant.params.PlantConfig` order, then the slave's
    inputs and outputs (:func:`own_reals`, Reals only), then its own parameters (:data:`OWN_PARAMETERS`);
    the build-time constants (:data:`CONSTANTS`) last."""
    rows = [(p.generation, k) for k, p in PARAMETERS.items() if p.real == real]
    if real:
        rows += [(OWN_REAL_GENERATIONS.get(k, 0), k) for k in own_reals(1, 1)]
    rows += [(p.generation, k) for k, p in OWN_PARAMETERS.items() if p.real == real]
    keys = tuple(k for _, k in sorted(rows, key=lambda r: r[0]))  # stable: declaration order kept
    return keys if real else keys + tuple(CONSTANTS)


#: the Real variables, block by block in value-reference order (:func:`layout`)
REAL_LAYOUT = layout(real=True)
#: the string / integer / boolean variables after the Reals, in value-reference order: parameters
#: (the plant's and the slave's own) and the build-time constants (:func:`layout`)
OTHER_LAYOUT = layout(real=False)
#: the non-Real parameters, held as attributes (pythonfmu's mechanism), with their Python types
ATTR_TYPES = {k: p.python_type for k in OTHER_LAYOUT if (p := FMU_PARAMETERS.get(k)) is not None and not p.real}


def real_table(cfg: PlantConfig, N: int, B: int) -> RealTable:
    """The Reals, block by block in :data:`REAL_LAYOUT` order (:class:`RealTable`): a parameter
    from its :class:`Param` (a fixed parameter, start value from ``cfg``), the slave's own
    inputs and outputs from :func:`own_reals`."""
    P, fixed, ex = Fmi2Causality.parameter, Fmi2Variability.fixed, Fmi2Initial.exact
    own = own_reals(N, B)
    blocks: list[tuple] = []
    for key in REAL_LAYOUT:
        par = FMU_PARAMETERS.get(key)
        if par is not None:
            fam = family(key, N) if par.fmu == "per_mode" else family(key)
            start = getattr(cfg, key) if key in PARAMETERS else OWN_STARTS[key]
            row = (fam, start, P, fixed, ex, par.unit, par.description)
        else:
            row = own[key]
        (prefix, dims), start, caus, var, init, unit, desc = row
        st = np.array(np.broadcast_to(np.asarray(start, float), (math.prod(dims),)))
        blocks.append((key, prefix, dims, st, caus, var, init, unit, desc))
    return RealTable(blocks)


class RealTable:
    """The Real variables of one slave class, by block: their start values, slices, and the
    pythonfmu Real objects made only when asked for (an error message names one; the model
    description, written at build time, asks for all). At B = 1000, N = 64 that is ~330 000
    variables: making them all took seconds at every fmi2Instantiate."""

    def __init__(self, blocks: list[tuple]):
        # blocks: (key, prefix, dims, start (n,), causality, variability, initial, unit, description)
        self.blocks = blocks
        sizes = [len(b[3]) for b in blocks]
        self.first = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        self.n = int(self.first[-1])
        self.starts = np.concatenate([b[3] for b in blocks]) if blocks else np.zeros(0)
        self.slices = {b[0]: slice(int(a), int(a + n)) for b, a, n in zip(blocks, self.first, sizes)}
        self._objs: dict[int, Real] = {}

    def _block(self, vr: int) -> int:
        return int(np.searchsorted(self.first, vr, side="right") - 1)

    def unit(self, vr: int) -> str:
        return self.blocks[self._block(vr)][7]

    def real(self, vr: int) -> Real:
        v = self._objs.get(vr)
        if v is None:
            k = self._block(vr)
            _, prefix, dims, start, caus, var, init, _, desc = self.blocks[k]
            i = vr - int(self.first[k])
            v = Real(
                family_name(prefix, dims, i),
                start=float(start[i]) if init != Fmi2Initial.calculated else None,
                causality=caus,
                variability=var,
                initial=init,
                description=desc,
                getter=NOGET,
                setter=None,
            )
            v.value_reference = vr
            self._objs[vr] = v
        return v


class Variables(dict):
    """A slave's ``vars`` (value reference -> variable): the Reals 0..n_real-1 come from the class's
    :class:`RealTable` on first use, the other variables are registered by pythonfmu as usual
    (their value references n_real, n_real + 1, ...: ``len`` counts the Reals)."""

    def __init__(self, table: RealTable):
        super().__init__()
        self.table = table

    def __missing__(self, vr):
        if isinstance(vr, int) and 0 <= vr < self.table.n:
            return self.table.real(vr)
        raise KeyError(vr)

    def get(self, vr, default=None):
        try:
            return self[vr]
        except KeyError:
            return default

    def __contains__(self, vr):
        return (isinstance(vr, int) and 0 <= vr < self.table.n) or super().__contains__(vr)

    def __len__(self):
        return self.table.n + super().__len__()

    def __bool__(self):
        return len(self) > 0

    def keys(self):
        return list(range(len(self)))

    def __iter__(self):
        return iter(range(len(self)))

    def values(self):
        return [self[vr] for vr in range(len(self))]

    def items(self):
        return [(vr, self[vr]) for vr in range(len(self))]


def NOGET():  # Real getters are never called: get_real reads the flat buffer
    raise RuntimeError("Real variables are read through get_real")
