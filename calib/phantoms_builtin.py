"""Built-in wire phantoms: PLUS fCal 1.2/2.0, seed 003's multi-layer N-wire, seed 004's five wires.

All coordinates are millimetres in the phantom frame, with z pointing towards
the probe (the probe images the phantom from above, so the first pattern
listed is the one nearest the probe, as in PLUS's fCal definitions).

- **fCal 1.2** and **fCal 2.0**: the wire and landmark coordinates of PLUS's
  own phantom definitions (``PhantomDefinition`` of
  ``PlusDeviceSet_fCal_Sim_SpatialCalibration_1.2.xml`` in PlusLibData and of
  PLUS's fCal 2.0 configurations; Lasso et al., "PLUS: open-source toolkit for
  ultrasound-guided intervention systems", IEEE TBME 61(10), 2014,
  doi:10.1109/TBME.2014.2322864): three N-wires in planes 5 mm (1.2) or
  10 mm (2.0) apart.
- **seed 003's multi-layer phantom** (Fig. 4a and Section V-A): four layers
  of wires 20 mm apart; the first layer holds one N, each other layer five
  coplanar wires whose alternate wires are parallel, so every three adjacent
  wires make an N and the layer gives three middle-wire points — 1 + 3·3 = 10
  calibration points per image. The paper gives the layer count, the layer
  interval and the point count but no wire coordinates; the 20 mm lateral
  pitch between parallel wires, the 40 mm between the front and back walls
  and the six shell divots (Fig. 3c) are our choice.
- **seed 004's five-wire phantom** (Fig. 2): five nylon wires, none parallel
  to another, in a water tank imaged at 5 cm depth. The paper digitises the
  wire end points with a tracked pointer and publishes no coordinates; the
  wires below span that depth range and are our choice.

Written out here (not read from files at run time) so that the tests, the
simulator and ``usnav calibrate probe --phantom fcal-1.2`` need no data folder.
"""

from __future__ import annotations

from calib.choices import BUILTIN_PHANTOM_NAMES
from calib.phantom import (
    FREE_WIRES,
    MULTI_NWIRE,
    NWIRE,
    Landmark,
    PhantomDefinition,
    Wire,
    WirePattern,
)

__all__ = [
    "BUILTIN_PHANTOMS",
    "builtin_phantom",
    "fcal_1_2",
    "fcal_2_0",
    "seed003_multilayer",
    "seed004_five_wire",
]


def _pattern(kind: str, wires) -> WirePattern:
    return WirePattern(kind, tuple(Wire(n, f, b) for n, f, b in wires))


def _landmarks(items) -> tuple[Landmark, ...]:
    return tuple(Landmark(n, p) for n, p in items)


def fcal_1_2() -> PhantomDefinition:
    """PLUS's fCal 1.2 phantom: three N-wires at z = 10, 5, 0 mm (the recordings in shared data)."""
    return PhantomDefinition(
        "fCAL",
        (
            _pattern(NWIRE, [("1:E2_e2", (20, 0, 10), (20, 40, 10)),
                             ("2:I2_f2", (40, 0, 10), (25, 40, 10)),
                             ("3:J2_j2", (45, 0, 10), (45, 40, 10))]),
            _pattern(NWIRE, [("4:E3_e3", (20, 0, 5), (20, 40, 5)),
                             ("5:F3_j3", (25, 0, 5), (45, 40, 5)),
                             ("6:K3_k3", (50, 0, 5), (50, 40, 5))]),
            _pattern(NWIRE, [("7:E4_e4", (20, 0, 0), (20, 40, 0)),
                             ("8:J4_f4", (45, 0, 0), (25, 40, 0)),
                             ("9:K4_k4", (50, 0, 0), (50, 40, 0))]),
        ),
        _landmarks([("#1", (95, 5, 15)), ("#2", (95, 40, 15)), ("#3", (95, 40, 0)),
                    ("#4", (95, 0, 0)), ("#5", (-25, 40, 15)), ("#6", (-25, 0, 10)),
                    ("#7", (-25, 0, 0)), ("#8", (-25, 40, 0))]),
        {"Name": "fCAL", "Type": "Multi-N", "Version": "1.2", "WiringVersion": "1.1",
         "Institution": "Queen's University PerkLab"},
    )


def fcal_2_0() -> PhantomDefinition:
    """PLUS's fCal 2.0 phantom: three N-wires at z = 20, 10, 0 mm."""
    return PhantomDefinition(
        "fCAL",
        (
            _pattern(NWIRE, [("7:G1_g1", (30, 0, 20), (30, 40, 20)),
                             ("8:L1_h1", (55, 0, 20), (35, 40, 20)),
                             ("9:M1_m1", (60, 0, 20), (60, 40, 20))]),
            _pattern(NWIRE, [("4:G3_g3", (30, 0, 10), (30, 40, 10)),
                             ("5:H3_l3", (35, 0, 10), (55, 40, 10)),
                             ("6:M3_m3", (60, 0, 10), (60, 40, 10))]),
            _pattern(NWIRE, [("1:H5_h5", (35, 0, 0), (35, 40, 0)),
                             ("2:L5_i5", (55, 0, 0), (40, 40, 0)),
                             ("3:M5_m5", (60, 0, 0), (60, 40, 0))]),
        ),
        _landmarks([("#1", (104.3, 5, 20)), ("#2", (104.3, 45, 20)), ("#3", (104.3, 45, 0)),
                    ("#4", (104.3, -5, 0)), ("#5", (-34.3, 45, 15)), ("#6", (-34.3, -5, 20)),
                    ("#7", (-34.3, -5, 0)), ("#8", (-34.3, 45, 0))]),
        {"Name": "fCAL", "Type": "Multi-N", "Version": "2.0", "WiringVersion": "2.0",
         "Institution": "Queen's University PerkLab"},
    )


def _zigzag_layer(prefix: str, z: float, x0: float, n_wires: int, pitch: float = 20.0,
                  depth: float = 40.0):
    """Wires of one layer at height ``z``: even wires along y, odd ones diagonal, all parallel.

    Wire 2k runs along y at ``x0 + k·pitch``; wire 2k+1 runs from the front of
    wire 2k to the back of wire 2k+2, so wires (i, i+1, i+2) always form an N
    whose outer wires are parallel (seed 003, Fig. 4a).
    """
    wires = []
    for i in range(n_wires):
        k, diagonal = divmod(i, 2)
        x = x0 + k * pitch
        if diagonal:
            wires.append((f"{prefix}{i + 1}", (x, 0.0, z), (x + pitch, depth, z)))
        else:
            wires.append((f"{prefix}{i + 1}", (x, 0.0, z), (x, depth, z)))
    return wires


def seed003_multilayer() -> PhantomDefinition:
    """Seed 003's calibration phantom: layers 20 mm apart, 1 N then three 5-wire layers."""
    layers = [_pattern(NWIRE, _zigzag_layer("L1W", 60.0, 10.0, 3))]
    for i, z in enumerate((40.0, 20.0, 0.0), start=2):
        layers.append(_pattern(MULTI_NWIRE, _zigzag_layer(f"L{i}W", z, 0.0, 5)))
    divots = [("D1", (-15, 5, 70)), ("D2", (-15, 38, 20)), ("D3", (55, 12, 65)),
              ("D4", (55, 30, 5)), ("D5", (10, -5, 72)), ("D6", (40, 45, 30))]
    return PhantomDefinition(
        "seed003-multilayer", tuple(layers), _landmarks(divots),
        {"Source": "seed 003 (Fig. 4a, Section V-A)", "LayerIntervalMm": "20",
         "Note": "lateral pitch, wall distance and divots chosen by usnav"},
    )


def seed004_five_wire() -> PhantomDefinition:
    """Seed 004's five-wire phantom: five non-parallel wires 10–40 mm below the probe."""
    wires = [("W1", (-15, 0, 35), (-5, 60, 25)),
             ("W2", (0, 0, 15), (-8, 60, 30)),
             ("W3", (10, 0, 38), (14, 60, 12)),
             ("W4", (22, 0, 18), (28, 60, 36)),
             ("W5", (-25, 0, 20), (-18, 60, 15))]
    corners = [("R1", (-35, -5, 50)), ("R2", (35, -5, 50)), ("R3", (35, 65, 50)),
               ("R4", (-35, 65, 45))]
    return PhantomDefinition(
        "seed004-five-wire", (_pattern(FREE_WIRES, wires),), _landmarks(corners),
        {"Source": "seed 004 (Fig. 2)", "Note": "wire coordinates chosen by usnav"},
    )


# the names are calib.choices' (the command line lists them without loading numpy)
BUILTIN_PHANTOMS = dict(zip(BUILTIN_PHANTOM_NAMES,
                            (fcal_1_2, fcal_2_0, seed003_multilayer, seed004_five_wire),
                            strict=True))


def builtin_phantom(name: str) -> PhantomDefinition:
    """The built-in phantom called ``name`` (one of :data:`BUILTIN_PHANTOMS`)."""
    key = str(name).lower()
    if key not in BUILTIN_PHANTOMS:
        raise ValueError(
            f"phantom {name!r}: not a built-in phantom (have {', '.join(BUILTIN_PHANTOMS)})"
        )
    return BUILTIN_PHANTOMS[key]()
