"""LS-DYNA keyword decks as spg-jax scenes: ``spg-jax import DECK.k --out scene.toml`` and
``spg-jax run DECK.k``.

A deck is read with PyDYNA's keyword classes (``ansys-dyna-core``, the optional extra
``pip install "spg-jax[lsdyna]"``), which expand ``*INCLUDE``, substitute ``*PARAMETER``
(``&name``) and give every card field with LS-DYNA's defaults. ``import_deck`` maps what spg-jax
has onto a scene (a TOML dict) and a mesh (the SPG parts' nodes and solid elements, with the
deck's node sets and parts as point data ``node_set:SID`` / ``part:PID``, which the scene's
``{node_set = "SID"}`` and ``{part = PID}`` selectors name), converted to SI from the deck's unit
system. Everything else is reported: a keyword spg-jax does not understand is listed (with
``strict`` it is an error), and a field spg-jax cannot honour is refused with its card and field
named. What a mapping changes is stated in the report's notes.

Keywords understood (others are listed as not understood):

* ``*KEYWORD``, ``*TITLE``, ``*INCLUDE``, ``*PARAMETER``, ``*CONTROL_UNITS`` (or ``units``),
  ``*END``;
* ``*NODE``; ``*ELEMENT_SOLID`` (hexahedra; tetrahedra given as hexahedra whose nodes 4-8
  coincide, or with only 4 distinct nodes; other degenerate hexahedra, such as wedges and
  pyramids with repeated nodes, stay trilinear hexahedra, whose volume is exact);
* ``*PART`` with ``*SECTION_SOLID_SPG`` (ELFORM 47) and ``*MAT_ELASTIC``,
  ``*MAT_JOHNSON_COOK`` / ``*MAT_015`` (with ``*EOS_LINEAR_POLYNOMIAL``: bulk modulus C1),
  ``*MAT_PLASTIC_KINEMATIC`` / ``*MAT_003`` (isotropic, BETA = 1: Johnson–Cook with n = 1);
* ``*SET_NODE_LIST`` (and ``_GENERATE``), ``*SET_PART_LIST``;
* ``*BOUNDARY_SPC_SET`` / ``_NODE``, ``*BOUNDARY_PRESCRIBED_MOTION_SET`` / ``_NODE``
  (velocity, constant or ramped ``*DEFINE_CURVE``);
* ``*INITIAL_VELOCITY``, ``*INITIAL_VELOCITY_GENERATION``, ``*INITIAL_VELOCITY_NODE`` (one
  velocity for the whole body, the only initial state a scene has);
* ``*RIGIDWALL_PLANAR`` (frictionless: the kinematic wall), ``*CONTROL_TERMINATION``,
  ``*CONTROL_TIMESTEP`` (TSSFAC, DT2MS < 0 mass scaling), ``*DATABASE_BINARY_D3PLOT`` (DT: the
  number of frames), ``*DEFINE_CURVE``.

* one rigid part (``*MAT_RIGID``, solid elements) as the tool: its boundary surface, the feed
  along -z and the spin about z of ``*BOUNDARY_PRESCRIBED_MOTION_RIGID`` (DOF 3 and 7,
  constant curves), and the friction FS, FD, DC of one ``*CONTACT_...`` card.

* ``*PART`` with ``*SECTION_SOLID`` (ELFORM 1) and a deformable material: hexahedral finite
  elements (a [[part]] of section fem next to the SPG parts, sharing the interface nodes; the
  body itself without SPG parts), with ``*HOURGLASS`` / ``*CONTROL_HOURGLASS`` (IHQ, QM) and
  ``*MAT_ADD_EROSION`` (EFFEPS).

The SPG parts share one section and material, and so do the finite-element parts; the two groups
may have different materials of the same model (the fem [[part]] then has its own material
table).
"""
from __future__ import annotations

import dataclasses
import logging
import math
import warnings
from collections import Counter
from pathlib import Path

import numpy as np

from .contact.tool import frame_from_axis
from .particles import hex_volumes

__all__ = ["DeckError", "UnitSystem", "parse_units", "ImportedDeck", "import_deck", "inventory", "write_scene",
           "is_deck", "DECK_SUFFIXES"]

DECK_SUFFIXES = (".k", ".key", ".dyn", ".kw")

# unit names -> factor to SI (LS-DYNA *CONTROL_UNITS names and common short forms)
LENGTHS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "um": 1e-6, "micron": 1e-6, "in": 0.0254, "ft": 0.3048}
TIMES = {"s": 1.0, "sec": 1.0, "ms": 1e-3, "us": 1e-6, "micro_s": 1e-6, "min": 60.0}
MASSES = {"kg": 1.0, "g": 1e-3, "mg": 1e-6, "t": 1e3, "ton": 1e3, "mtrc_ton": 1e3, "tonne": 1e3,
          "lbf*s^2/in": 4.4482216152605 / 0.0254, "slug": 4.4482216152605 / 0.3048}
TEMPERATURES = {"k": 0.0, "c": 273.15}  # offset to kelvin

# the keywords this module reads (PyDYNA class names); others are "not understood"
UNDERSTOOD = {
    "Keyword", "Title", "Parameter", "ParameterExpression", "Include", "ControlUnits", "End",
    "Node", "ElementSolid", "Part", "SectionSolidSpg", "SectionSolid",
    "MatElastic", "MatJohnsonCook", "Mat015", "MatPlasticKinematic", "Mat003", "EosLinearPolynomial",
    "SetNodeList", "SetNodeListGenerate", "SetPartList",
    "BoundarySpcSet", "BoundarySpcNode", "BoundaryPrescribedMotionSet", "BoundaryPrescribedMotionNode",
    "InitialVelocity", "InitialVelocityGeneration", "InitialVelocityNode",
    "RigidwallPlanar", "ControlTermination", "ControlTimestep", "DatabaseBinaryD3Plot", "DefineCurve",
    "MatRigid", "BoundaryPrescribedMotionRigid", "Hourglass", "ControlHourglass", "MatAddErosion",
}
# contacts whose friction (FS, FD, DC) spg-jax's tool contact takes (its own penalty contact)
CONTACTS = {"ContactAutomaticNodesToSurface", "ContactAutomaticSurfaceToSurface", "ContactNodesToSurface",
            "ContactSurfaceToSurface", "ContactErodingNodesToSurface", "ContactErodingSurfaceToSurface",
            "ContactFormingNodesToSurface", "ContactFormingSurfaceToSurface", "ContactAutomaticOneWaySurfaceToSurface",
            "ContactSpg"}
UNDERSTOOD |= CONTACTS
# LS-DYNA's ASCII outputs and what spg-jax writes of each, every step, in history.csv
ASCII_DATABASES = {
    "DatabaseGlstat": "the global energies (kinetic_energy_J, internal_energy_J, ..., energy_error)",
    "DatabaseMatsum": "the energies of the one deformable body (kinetic_energy_J, internal_energy_J, ...)",
    "DatabaseRcforc": "the tool's contact forces (thrust_N, torque_Nm, tool force and work columns)",
    "DatabaseRwforc": "the rigid wall's force (wall_force_N)",
    "DatabaseSpcforc": "reaction_force probes of every constrained component of each *BOUNDARY_SPC",
    "DatabaseNodout": "displacement and velocity probes of the *DATABASE_HISTORY_NODE nodes",
}
UNDERSTOOD |= set(ASCII_DATABASES) | {"DatabaseHistoryNode"}
# the scene part of a deck's finite-element parts next to its SPG parts
FEM_PART = "fem"
# LS-DYNA's support sizes when DX, DY, DZ are blank, by KERNEL
DEFAULT_SUPPORT = {0: 1.6, 1: 1.8, 2: 1.5}


class DeckError(ValueError):
    """A deck spg-jax cannot run as it stands: the message names the keyword, card and field."""


def is_deck(path) -> bool:
    """Whether ``path`` names an LS-DYNA keyword file (by its suffix, ``DECK_SUFFIXES``)."""
    return Path(str(path)).suffix.lower() in DECK_SUFFIXES


@dataclasses.dataclass(frozen=True)
class UnitSystem:
    """A consistent unit system: length, time and mass factors to SI (m, s, kg), a temperature
    offset to kelvin; every other unit is derived (force = mass length / time², ...)."""

    name: str
    length: float
    time: float
    mass: float
    temperature_offset: float = 0.0

    @property
    def velocity(self) -> float:
        return self.length / self.time

    @property
    def density(self) -> float:
        return self.mass / self.length ** 3

    @property
    def stress(self) -> float:
        return self.mass / (self.length * self.time ** 2)

    @property
    def specific_heat(self) -> float:  # energy / (mass K) = length² / time²
        return (self.length / self.time) ** 2


def parse_units(text: str) -> UnitSystem:
    """'LENGTH-TIME-MASS[-TEMP]', e.g. 'm-s-kg' (SI), 'mm-s-t' (N, MPa), 'mm-ms-kg' (kN, GPa),
    'mm-ms-g' (N, MPa), with temperature k (default) or c."""
    parts = [p.strip().lower() for p in str(text).split("-")]
    if len(parts) not in (3, 4):
        raise DeckError(f"units {text!r}: give LENGTH-TIME-MASS[-TEMP], e.g. 'mm-ms-kg' or 'm-s-kg-k' "
                        f"(lengths {sorted(LENGTHS)}, times {sorted(TIMES)}, masses {sorted(MASSES)}, "
                        f"temperatures {sorted(TEMPERATURES)})")
    tables = (("length", LENGTHS), ("time", TIMES), ("mass", MASSES), ("temperature", TEMPERATURES))
    values = []
    for p, (what, table) in zip(parts, tables):
        if p not in table:
            raise DeckError(f"units {text!r}: {what} {p!r} is not one of {sorted(table)}")
        values.append(table[p])
    return UnitSystem(str(text), *values)


@dataclasses.dataclass(frozen=True)
class ImportedDeck:
    """A deck as a scene: ``scene`` (raw scene dict; ``geometry.path`` is filled by
    ``write_scene``), ``mesh`` (meshio.Mesh of the SPG parts in SI, with point data
    ``node_set:SID`` and ``part:PID``), ``units`` (the deck's), ``notes`` (what a mapping
    changed or left out), ``not_understood`` ({keyword: count}), ``element_ids`` [E] and
    ``node_ids`` [P] (the deck's ids of the mesh's cells and points, in order), ``tool_mesh``
    (the rigid tool's boundary triangles in the tool frame, SI; None without a tool),
    ``fem_mesh`` (the finite-element parts' hexahedra, SI, with the same point data, when the
    deck has SPG parts too: a [[part]] of section fem sharing the interface nodes; a deck of
    finite elements alone has them in ``mesh``, geometry.section = fem); ``fem_material`` (that
    part's own material fields, SI, when its *MAT differs from the SPG parts'; None: theirs)."""

    scene: dict
    mesh: object
    units: UnitSystem
    notes: tuple
    not_understood: dict
    node_ids: np.ndarray
    element_ids: np.ndarray
    tool_mesh: object = None
    fem_mesh: object = None
    fem_material: dict | None = None

    def report(self) -> str:
        """What was understood, the notes and the keywords not understood, as text."""
        g = self.mesh
        n_cells = sum(len(c.data) for c in g.cells)
        section = "finite elements" if self.scene["geometry"].get("section") == "fem" else "SPG"
        lines = [f"deck: {len(g.points)} nodes, {n_cells} solid elements ({', '.join(c.type for c in g.cells)}) as "
                 f"{section}, units {self.units.name} converted to SI"]
        if self.fem_mesh is not None:
            lines.append(f"finite elements: {len(self.fem_mesh.points)} nodes, {len(self.fem_mesh.cells[0].data)} "
                         f"hexahedra (ELFORM 1, IHQ {self.scene['fem']['IHQ']}, QM {self.scene['fem']['QM']:g}"
                         + (f", erosion at EFFEPS {self.scene['fem']['EFFEPS']:g}" if "EFFEPS" in self.scene["fem"] else "")
                         + "), sharing the interface nodes")
        lines.append(f"material {self.scene['material']['model']}, {len(self.scene.get('bc', []))} boundary "
                     f"conditions, end time {self.scene['time']['end_time']:.6g} s")
        lines += [f"note: {n}" for n in self.notes]
        if self.not_understood:
            lines.append("not understood (ignored): " + ", ".join(
                f"*{k}" + (f" x{c}" if c > 1 else "") for k, c in sorted(self.not_understood.items())))
        return "\n".join(lines)


# ----------------------------------------------------------------------------- reading


def _library():
    try:
        from ansys.dyna.core import Deck
    except ImportError:
        raise DeckError("reading LS-DYNA decks needs PyDYNA's keyword classes: pip install \"spg-jax[lsdyna]\" "
                        "(ansys-dyna-core)") from None
    return Deck


class _Dropped(logging.Handler):
    """Collects the keyword reader's 'extra fields will be ignored' warnings."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.messages = []

    def emit(self, record):
        text = record.getMessage()
        if "extra fields will be ignored" in text:
            self.messages.append(text)


def _blank(v) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v))


def _value(kw, field: str, default=None):
    v = getattr(kw, field, None)
    return default if _blank(v) else v


def _keyword_name(kw) -> str:
    sub = getattr(kw, "subkeyword", "")
    return f"{kw.keyword}_{sub}" if sub and sub != kw.keyword else kw.keyword


def _normalizer(Deck):
    """An import handler of ansys-dyna-core (it sees every keyword block, in included files too,
    before the library reads it) that mends two things the library does not do: keyword names
    in lower or mixed case (LS-DYNA ignores case; the library reads upper case only) are read
    upper-cased, and the node ids of every line of *DATABASE_HISTORY_NODE are collected (the
    library keeps its first line only)."""
    from ansys.dyna.core.lib.import_handler import ImportHandler

    class Normalizer(ImportHandler):
        def __init__(self):
            self.history_nodes: list[int] = []
            self.errors: list[str] = []  # raised after reading (the library may catch what a handler raises)

        def before_import(self, context, keyword, buffer):
            text = buffer.read()
            head = keyword.strip().upper()
            if head == "*DATABASE_HISTORY_NODE":
                for line in text.splitlines()[1:]:
                    if not line.strip() or line.startswith("$"):
                        continue
                    fields = line.split(",") if "," in line else [line[i:i + 10] for i in range(0, len(line), 10)]
                    try:
                        self.history_nodes += [int(f) for f in fields if f.strip() and int(f) > 0]
                    except ValueError:
                        self.errors.append(f"*DATABASE_HISTORY_NODE: {line.strip()!r} is not a line of node ids")
            if keyword.strip() == head:
                return True
            sub = Deck(format=context.deck.format)
            sub.loads(_upper_keywords(text))
            for kw in sub.all_keywords:
                if not isinstance(kw, str):
                    kw.deck = None  # move it from the scratch deck
                context.deck.append(kw)
            return False

    return Normalizer()


def _read(path: Path):
    """(keywords, not understood {name: count}, title, keywords the reader could not parse,
    *DATABASE_HISTORY_NODE node ids) of the deck with its includes expanded."""
    Deck = _library()
    deck = Deck()
    normalizer = _normalizer(Deck)
    deck.register_import_handler(normalizer)
    # ansys-dyna-core 0.12 reads a comma-separated line of a list card (*SET_NODE_LIST's node
    # lines) as if it held 2-3 fields and drops the rest, with only a logged warning: caught
    # here and refused, never a set with members missing
    line_log = logging.getLogger("ansys.dyna.core.lib.kwd_line_formatter")
    dropped = _Dropped()
    line_log.addHandler(dropped)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            deck.loads(_upper_keywords(path.read_text(encoding="latin-1")))
            flat = deck.expand(cwd=str(path.parent), recurse=True)
        except FileNotFoundError as e:
            raise DeckError(f"{path}: {e}") from None
        except Exception as e:  # the library's parse errors name the card
            raise DeckError(f"{path}: the deck could not be read: {type(e).__name__}: {e}") from None
        finally:
            line_log.removeHandler(dropped)
    if normalizer.errors:
        raise DeckError(f"{path}: {normalizer.errors[0]}")
    if dropped.messages:
        raise DeckError(f"{path}: the keyword reader (ansys-dyna-core) drops fields of {len(dropped.messages)} "
                        f"comma-separated lines ({dropped.messages[0]}): write list cards such as *SET_NODE_LIST "
                        f"in LS-DYNA's fixed 10-column format")
    keywords = list(flat.keywords)
    unknown, unread = Counter(), []
    understood = {n.lower() for n in UNDERSTOOD}
    for text in flat.string_keywords:
        first = text.strip().split("\n", 1)[0].strip()
        head = first.upper().lstrip("*")
        unknown[head] += 1
        if head.replace("_", "").lower() in understood:
            unread.append(first)
    for kw in keywords:
        if type(kw).__name__ not in UNDERSTOOD:
            unknown[_keyword_name(kw)] += 1
    return ([kw for kw in keywords if type(kw).__name__ in UNDERSTOOD], dict(unknown), str(deck.title or "").strip(),
            unread, normalizer.history_nodes)


def _upper_keywords(text: str) -> str:
    """text with its keyword lines (those starting with "*") in upper case."""
    return "\n".join(line.upper() if line.startswith("*") else line for line in text.splitlines())


def _by_id(keywords, cls_names, field, what):
    """{id: card} of the keywords of cls_names, each card set of a keyword that holds several
    (*SECTION_SOLID, *HOURGLASS) on its own."""
    out = {}
    for kw in keywords:
        if type(kw).__name__ in cls_names:
            for card in getattr(kw, "sets", None) or [kw]:
                key = int(_value(card, field, 0))
                if key in out:
                    raise DeckError(f"*{_keyword_name(kw)} {field.upper()} = {key}: {what} {key} is defined twice")
                out[key] = card
    return out


# ----------------------------------------------------------------------------- mesh


def _nodes(keywords):
    frames = [kw.nodes for kw in keywords if type(kw).__name__ == "Node"]
    if not frames:
        raise DeckError("the deck has no *NODE")
    ids = np.concatenate([np.asarray(f["nid"], np.int64) for f in frames])
    xyz = np.concatenate([np.asarray(f[["x", "y", "z"]], float) for f in frames])
    uniq, counts = np.unique(ids, return_counts=True)
    if np.any(counts > 1):
        raise DeckError(f"*NODE: node {int(uniq[counts > 1][0])} is defined twice")
    return ids, xyz


def _solids(keywords):
    frames = [kw.elements for kw in keywords if type(kw).__name__ == "ElementSolid"]
    if not frames:
        raise DeckError("the deck has no *ELEMENT_SOLID")
    eid = np.concatenate([np.asarray(f["eid"], np.int64) for f in frames])
    pid = np.concatenate([np.asarray(f["pid"], np.int64) for f in frames])
    conn = np.concatenate([np.asarray(f[[f"n{i}" for i in range(1, 9)]].fillna(0), np.int64) for f in frames])
    uniq, counts = np.unique(eid, return_counts=True)
    if np.any(counts > 1):
        raise DeckError(f"*ELEMENT_SOLID: element {int(uniq[counts > 1][0])} is defined twice")
    return eid, pid, conn


def _points(ids, xyz, node_ids, eid, conn) -> np.ndarray:
    """[P, 3] the *NODE coordinates (deck units) of node_ids (sorted deck ids), from the deck's
    ids [M] and xyz [M, 3]; DeckError naming the first element (eid, conn) using an undefined
    node."""
    order = np.argsort(ids, kind="stable")
    at = np.minimum(np.searchsorted(ids[order], node_ids), ids.size - 1)
    found = ids[order][at] == node_ids
    if not found.all():
        node = int(node_ids[~found][0])
        bad = int(eid[np.any(conn == node, axis=1)][0])
        raise DeckError(f"*ELEMENT_SOLID element {bad}: node {node} is not defined by any *NODE")
    return xyz[order[at]]


def _cells(eid, conn, node_ids, xyz):
    """VTK cells {hexahedron: [E, 8], tetra: [E, 4]} of deck connectivity conn [E, 8] (deck node
    ids, 0 = blank) as indices into node_ids (sorted, holding every id used), xyz [P, 3] their
    coordinates, and the deck element ids of each block, in order. A row of four distinct nodes
    (in any of LS-DYNA's tetrahedron forms) is a tetrahedron, oriented positively; eight node
    fields with 5-8 distinct nodes a hexahedron (degenerate ones trilinear)."""
    index = np.where(conn > 0, np.searchsorted(node_ids, np.maximum(conn, 0)), -1)
    given = conn > 0
    # a field is new when no earlier field of its row holds the same node
    new = given & ~np.any((conn[:, :, None] == conn[:, None, :]) & np.tri(8, 8, -1, bool).T[None], axis=1)
    distinct = new.sum(axis=1)
    is_tet = distinct == 4
    is_hex = given.all(axis=1) & (distinct >= 5)
    bad = ~(is_tet | is_hex)
    if bad.any():
        e = int(np.flatnonzero(bad)[0])
        nodes = [int(n) for n, f in zip(conn[e], new[e]) if f]
        raise DeckError(f"*ELEMENT_SOLID element {int(eid[e])}: {len(nodes)} distinct nodes {nodes}: neither a "
                        f"hexahedron (8 nodes, degenerate ones with 5-7 distinct) nor a tetrahedron (4)")
    cells, ids = {}, []
    if is_hex.any():
        cells["hexahedron"] = index[is_hex]
        ids.append(eid[is_hex])
    if is_tet.any():
        rows = index[is_tet]
        first = np.argsort(~new[is_tet], axis=1, kind="stable")[:, :4]  # the distinct fields, in order
        tets = np.take_along_axis(rows, first, axis=1)
        x = xyz[tets]
        flip = np.linalg.det(x[:, 1:] - x[:, :1]) < 0
        tets[flip, 1], tets[flip, 2] = tets[flip, 2].copy(), tets[flip, 1].copy()
        cells["tetra"] = tets
        ids.append(eid[is_tet])
    return cells, np.concatenate(ids).astype(np.int64)


def _node_sets(keywords):
    """{sid: set of deck node ids}."""
    out = {}
    for kw in keywords:
        name = type(kw).__name__
        if name == "SetNodeList":
            nodes = np.asarray(kw.nodes.data if hasattr(kw.nodes, "data") else list(kw.nodes), float)
            members = {int(n) for n in nodes[~np.isnan(nodes)] if n > 0}
        elif name == "SetNodeListGenerate":
            members = set()
            for b in range(1, 5):
                lo, hi = _value(kw, f"b{b}beg", 0), _value(kw, f"b{b}end", 0)
                if lo and hi:
                    members |= set(range(int(lo), int(hi) + 1))
        else:
            continue
        sid = int(kw.sid)
        if sid in out:
            raise DeckError(f"*SET_NODE: set {sid} is defined twice")
        out[sid] = members
    return out


def _part_sets(keywords):
    out = {}
    for kw in keywords:
        if type(kw).__name__ == "SetPartList":
            parts = np.asarray(kw.parts.data if hasattr(kw.parts, "data") else list(kw.parts), float)
            out[int(kw.sid)] = {int(p) for p in parts[~np.isnan(parts)] if p > 0}
    return out


# ----------------------------------------------------------------------------- cards


def _parts(keywords):
    """{pid: (secid, mid, eosid, hgid, heading)}."""
    out = {}
    for kw in keywords:
        if type(kw).__name__ != "Part":
            continue
        for _, row in kw.parts.iterrows():
            pid = int(row["pid"])
            if pid in out:
                raise DeckError(f"*PART {pid} is defined twice")
            eos, hg = row.get("eosid"), row.get("hgid")
            out[pid] = (int(row["secid"]), int(row["mid"]), 0 if _blank(eos) else int(eos),
                        0 if _blank(hg) else int(hg), str(row.get("heading") or "").strip())
    return out


def _refuse_unless(cond: bool, card: str, field: str, value, why: str):
    if not cond:
        raise DeckError(f"*{card} {field} = {value!r}: {why}")


def _section(sec, units: UnitSystem, notes: list) -> dict:
    """spg.* of a *SECTION_SOLID_SPG."""
    card = f"SECTION_SOLID_SPG {int(sec.secid)}"
    elform = int(_value(sec, "elform", 47))
    _refuse_unless(elform == 47, card, "ELFORM", elform, "spg-jax runs SPG (ELFORM 47) only")
    for f in ("aet", "cohoff", "gaskeit", "boxid", "isc", "nip"):
        v = _value(sec, f, 0)
        _refuse_unless(v in (0, 0.0), card, f.upper(), v, "this option is not available in spg-jax (leave it blank or 0)")
    kernel = int(_value(sec, "kernel", 0))
    _refuse_unless(kernel in (0, 1, 2), card, "KERNEL", kernel, "spg-jax has KERNEL 0, 1 and 2")
    itb = int(_value(sec, "itb", 0))
    _refuse_unless(itb in (0, 1, 2), card, "ITB", itb,
                   "MC-SPG (ITB 3) is not available: spg-jax has one stabilization of nodal integration")
    if itb in (1, 2):
        notes.append(f"{card} ITB = {itb}: spg-jax's own stabilization of nodal integration is used "
                     f"(spg.plastic_stabilization = shared_yield), not LS-DYNA's fluid-particle approximation")
    idam = int(_value(sec, "idam", 1))
    _refuse_unless(idam in (1, 3), card, "IDAM", idam, "spg-jax's bond failure has IDAM 1 (effective plastic strain) "
                   "and 3 (maximum shear strain)")
    support = DEFAULT_SUPPORT[kernel]
    out = {
        "DX": float(_value(sec, "dx", support)), "DY": float(_value(sec, "dy", support)),
        "DZ": float(_value(sec, "dz", support)),
        "ISPLINE": int(_value(sec, "ispline", 0)), "KERNEL": kernel, "SMSTEP": int(_value(sec, "smstep", 0)),
        "IDAM": idam, "FS": float(_value(sec, "fs", 1.0e11)), "STRETCH": float(_value(sec, "stretch", 1.0e10)),
        "plastic_stabilization": "shared_yield",
    }
    return out


# the erosion criteria of *MAT_ADD_EROSION besides EFFEPS, which spg-jax does not have
EROSION_REFUSED = ("mxpres", "mneps", "voleps", "mnpres", "sigp1", "sigvm", "mxeps", "epssh", "sigth", "impulse",
                   "failtm", "idam")


def _fem_section(sec, hourglass, control, erosion, notes: list) -> dict:
    """fem.* of a *SECTION_SOLID (ELFORM 1) with its part's *HOURGLASS (or *CONTROL_HOURGLASS)
    and the material's *MAT_ADD_EROSION (None: none)."""
    card = f"SECTION_SOLID {int(sec.secid)}"
    elform = int(_value(sec, "elform", 1))
    _refuse_unless(elform == 1, card, "ELFORM", elform, "spg-jax's finite elements are ELFORM 1 (8-node hexahedra, "
                   "one-point integration with hourglass control)")
    source, ihq, qm = "LS-DYNA's default", 1, 0.1
    if hourglass is not None:
        source, ihq, qm = (f"*HOURGLASS {int(hourglass.hgid)}", int(_value(hourglass, "ihq", 1)),
                           float(_value(hourglass, "qm", 0.1)))
    elif control is not None:
        source, ihq, qm = ("*CONTROL_HOURGLASS", int(_value(control, "ihq", 1)), float(_value(control, "qh", 0.1)))
    _refuse_unless(ihq in (0, 1, 2, 3, 4, 5), source, "IHQ", ihq, "spg-jax's hourglass control is the viscous form "
                   "(IHQ 0-3) or the Flanagan-Belytschko stiffness form (IHQ 4, 5)")
    ihq = ihq or 1  # 0: LS-DYNA's default, the viscous IHQ 1
    if ihq == 1:
        notes.append(f"{source}: IHQ 1 runs as spg-jax's viscous form, with the Flanagan-Belytschko vectors (LS-DYNA's "
                     f"IHQ 1 uses the raw hourglass base vectors, which do work on linear fields of distorted elements)")
    if ihq == 5:  # the stiffness form with exact volume integration: what spg-jax's IHQ 4 does
        notes.append(f"{source}: IHQ 5 runs as spg-jax's stiffness form fem.IHQ = 4, whose uniform gradient already "
                     f"integrates the element's volume exactly (LS-DYNA's IHQ 5)")
        ihq = 4
    out = {"IHQ": ihq, "QM": qm}
    if erosion is not None:
        ecard = f"MAT_ADD_EROSION {int(erosion.mid)}"
        for f in EROSION_REFUSED:
            v = _value(erosion, f, 0.0)
            _refuse_unless(v in (0, 0.0), ecard, f.upper(), v, "spg-jax erodes on the effective plastic strain "
                           "(EFFEPS) only")
        effeps = float(_value(erosion, "effeps", 0.0))
        if effeps > 0:
            out["EFFEPS"] = effeps
    return out


def _poisson_and_young(card: str, g: float, bulk: float):
    e = 9.0 * bulk * g / (3.0 * bulk + g)
    nu = (3.0 * bulk - 2.0 * g) / (2.0 * (3.0 * bulk + g))
    _refuse_unless(-1.0 < nu < 0.5, card, "G", g, f"with the bulk modulus {bulk:g} it gives Poisson's ratio {nu:g}")
    return e, nu


def _part_material(parts: dict, pid: int, materials: dict, eoses: dict, units: UnitSystem, notes: list) -> dict:
    """material.* (SI) of *PART pid's MID and EOSID (``_material``)."""
    _, mid, eosid, _, _ = parts[pid]
    mat = materials[mid]
    eos = eoses.get(eosid) if eosid else None
    if eosid and eos is None:
        raise DeckError(f"*PART {pid}: EOSID = {eosid} has no *EOS_LINEAR_POLYNOMIAL")
    if type(mat).__name__ not in ("MatJohnsonCook", "Mat015") and eos is not None:
        raise DeckError(f"*PART {pid}: EOSID = {eosid} with *{_keyword_name(mat)}: only *MAT_JOHNSON_COOK "
                        f"takes an equation of state here")
    return _material(mat, eos, units, notes)


def _material(mat, eos, units: UnitSystem, notes: list) -> dict:
    """material.* of a part's material (SI)."""
    name = type(mat).__name__
    mid = int(mat.mid)
    rho = float(_value(mat, "ro", 0.0)) * units.density
    if name == "MatElastic":
        card = f"MAT_ELASTIC {mid}"
        for f in ("da", "db"):
            v = _value(mat, f, 0.0)
            _refuse_unless(v == 0.0, card, f.upper(), v, "axial / bending damping is not available")
        return {"model": "elastic", "density": rho, "E": float(mat.e) * units.stress, "nu": float(mat.pr)}
    if name in ("MatPlasticKinematic", "Mat003"):
        card = f"MAT_PLASTIC_KINEMATIC {mid}"
        beta = float(_value(mat, "beta", 0.0))
        _refuse_unless(beta == 1.0, card, "BETA", beta, "spg-jax has isotropic hardening only (BETA = 1)")
        for f in ("src", "srp", "fs", "vp"):
            v = _value(mat, f, 0.0)
            _refuse_unless(v == 0.0, card, f.upper(), v, "strain-rate scaling, failure and viscoplasticity of "
                           "*MAT_PLASTIC_KINEMATIC are not mapped")
        e = float(mat.e) * units.stress
        etan = float(_value(mat, "etan", 0.0)) * units.stress
        _refuse_unless(0.0 <= etan < e, card, "ETAN", etan / units.stress, "the tangent modulus must lie in [0, E)")
        notes.append(f"{card}: bilinear isotropic hardening as Johnson–Cook A = SIGY, B = E ETAN / (E - ETAN), "
                     f"n = 1, C = 0, no thermal softening")
        return {"model": "johnson_cook", "density": rho, "E": e, "nu": float(mat.pr),
                "A": float(mat.sigy) * units.stress, "B": e * etan / (e - etan), "n": 1.0, "C": 0.0,
                "heating": False, "return_mapping": "newton"}
    card = f"MAT_JOHNSON_COOK {mid}"
    g = float(_value(mat, "g", 0.0)) * units.stress
    _refuse_unless(g > 0, card, "G", _value(mat, "g"), "the shear modulus must be positive")
    if eos is not None:
        ecard = f"EOS_LINEAR_POLYNOMIAL {int(eos.eosid)}"
        for f in ("c0", "c2", "c3", "c4", "c5", "c6", "e0"):
            v = _value(eos, f, 0.0)
            _refuse_unless(v == 0.0, ecard, f.upper(), v, "spg-jax's pressure is linear in the volume strain: "
                           "only C1 (the bulk modulus) may be non-zero")
        bulk = float(eos.c1) * units.stress
        e, nu = _poisson_and_young(card, g, bulk)
    else:
        e_card, pr = _value(mat, "e"), _value(mat, "pr")
        _refuse_unless(e_card is not None and pr is not None, card, "E, PR", (e_card, pr),
                       "without an *EOS_LINEAR_POLYNOMIAL the solid needs E and PR")
        e, nu = float(e_card) * units.stress, float(pr)
        g_from = e / (2.0 * (1.0 + nu))
        _refuse_unless(abs(g_from - g) <= 1e-3 * g, card, "G", g / units.stress,
                       f"E and PR give G = {g_from / units.stress:g}: the card disagrees with itself")
    for f, default in (("vp", 0.0), ("dtf", 0.0), ("rateop", 0.0), ("numint", 0.0)):
        v = _value(mat, f, default)
        _refuse_unless(v == default, card, f.upper(), v, "this option is not available in spg-jax")
    damage = [f for f in ("d1", "d2", "d3", "d4", "d5") if _value(mat, f, 0.0) != 0.0]
    if damage:
        notes.append(f"{card}: the Johnson–Cook damage constants {', '.join(d.upper() for d in damage)} are not used "
                     f"(failure in spg-jax is the SPG bond failure of *SECTION_SOLID_SPG FS)")
    it = int(_value(mat, "it", 0))
    t_offset = units.temperature_offset
    out = {"model": "johnson_cook", "density": rho, "E": e, "nu": nu,
           "A": float(mat.a) * units.stress, "B": float(_value(mat, "b", 0.0)) * units.stress,
           "n": float(_value(mat, "n", 1.0)), "C": float(_value(mat, "c", 0.0)), "m": float(_value(mat, "m", 1.0)),
           "T_melt": float(mat.tm) + t_offset, "T_room": float(_value(mat, "tr", 0.0)) + t_offset,
           "eps_dot0": float(_value(mat, "epso", 1.0)) / units.time,
           "cp": float(_value(mat, "cp", 0.0)) * units.specific_heat,
           "heating": False, "return_mapping": "newton" if it == 1 else "linearized"}
    if out["cp"] <= 0:
        del out["cp"]
    return out


def _curve(curves, lcid: int, card: str):
    """(abscissas, ordinates) of *DEFINE_CURVE lcid with its SFA, OFFA, SFO, OFFO applied, in the
    deck's units."""
    if lcid not in curves:
        raise DeckError(f"*{card} LCID = {lcid}: no *DEFINE_CURVE {lcid}")
    c = curves[lcid]
    t = np.asarray(c.curves["a1"], float) * float(_value(c, "sfa", 1.0) or 1.0) + float(_value(c, "offa", 0.0))
    v = np.asarray(c.curves["o1"], float) * float(_value(c, "sfo", 1.0) or 1.0) + float(_value(c, "offo", 0.0))
    if not v.size:
        raise DeckError(f"*DEFINE_CURVE {lcid} (used by *{card}): the curve has no points")
    return t, v


def _history(curves, lcid: int, card: str, units: UnitSystem, notes: list):
    """(peak, factors [[t s, factor], ...] or []) of a curve as a scene history: the ordinate of
    largest magnitude (the deck's units) and the ordinates over it, [] for a constant curve (a
    history is held at its last value, where LS-DYNA extrapolates: noted)."""
    t, v = _curve(curves, lcid, card)
    if np.allclose(v, v[-1], rtol=1e-12, atol=0.0):
        return float(v[-1]), []
    if t[0] < 0.0 or np.any(np.diff(t) <= 0.0):
        raise DeckError(f"*DEFINE_CURVE {lcid} (used by *{card}): its abscissas must start at t >= 0 and increase "
                        f"strictly, got {t.tolist()}")
    peak = float(v[np.argmax(np.abs(v))])
    notes.append(f"*{card}: *DEFINE_CURVE {lcid} is held at its last value after t = {t[-1] * units.time:.6g} s "
                 f"(LS-DYNA would extrapolate its last segment)")
    return peak, [[float(a) * units.time, float(b / peak)] for a, b in zip(t, v)]


def _bc_curve(curves, lcid: int, card: str, units: UnitSystem, notes: list):
    """(value, ramp time s, history) of a *DEFINE_CURVE as a bc velocity (value in the curve's
    ordinate units x SFO): rising linearly from 0 to a constant (a ramp), or else constant or
    any other curve as a history (``_history``)."""
    t, v = _curve(curves, lcid, card)
    if v.size >= 3 and v[0] == 0.0 and np.allclose(v[1:], v[-1], rtol=1e-12, atol=0.0) and t[0] <= 0.0 < t[1]:
        return float(v[-1]), float(t[1]) * units.time, []
    peak, history = _history(curves, lcid, card, units, notes)
    return peak, 0.0, history


def inventory(path) -> dict:
    """What a deck holds, before any mapping: {"title", "nodes": P, "solid_elements": E,
    "solid_parts": {pid: elements}, "keywords": {name: count} (understood), "not_understood":
    {name: count}}."""
    keywords, unknown, title, _, _ = _read(Path(path))
    has = {type(kw).__name__ for kw in keywords}
    nodes = _nodes(keywords)[0] if "Node" in has else np.zeros(0)
    eid, pid, _ = _solids(keywords) if "ElementSolid" in has else (np.zeros(0), np.zeros(0, np.int64), None)
    parts, counts = np.unique(pid, return_counts=True)
    return {"title": title, "nodes": int(nodes.size), "solid_elements": int(eid.size),
            "solid_parts": {int(p): int(c) for p, c in zip(parts, counts)},
            "keywords": dict(Counter(_keyword_name(kw) for kw in keywords)), "not_understood": unknown}


# ----------------------------------------------------------------------------- the scene


def import_deck(path, units: str | None = None, strict: bool = False) -> ImportedDeck:
    """Read the keyword deck ``path`` and map it onto a scene (``ImportedDeck``). ``units``:
    the deck's unit system (``parse_units``; required unless the deck has ``*CONTROL_UNITS``);
    ``strict``: a keyword spg-jax does not understand is an error instead of a listed item.
    Raises DeckError naming the keyword, card and field of what cannot be run."""
    import meshio

    path = Path(path)
    if not path.is_file():
        raise DeckError(f"deck {path} not found")
    keywords, unknown, title, unread, history_nodes = _read(path)
    if unread:
        raise DeckError(f"{path}: {unread[0]} could not be read by the keyword reader (ansys-dyna-core reads "
                        f"cards whose fields it can parse): check that card"
                        + (f" ({len(unread)} such keywords)" if len(unread) > 1 else ""))
    if strict and unknown:
        raise DeckError(f"{path}: keywords spg-jax does not understand (strict): " +
                        ", ".join(f"*{k}" for k in sorted(unknown)))
    notes: list[str] = []
    system = _units(keywords, units)

    ids, xyz = _nodes(keywords)
    eid, pid, conn = _solids(keywords)
    parts = _parts(keywords)
    sections = _by_id(keywords, ("SectionSolidSpg", "SectionSolid"), "secid", "section")
    materials = _by_id(keywords, ("MatElastic", "MatJohnsonCook", "Mat015", "MatPlasticKinematic", "Mat003",
                                  "MatRigid"), "mid", "material")
    eoses = _by_id(keywords, ("EosLinearPolynomial",), "eosid", "equation of state")
    curves = _by_id(keywords, ("DefineCurve",), "lcid", "curve")

    used_parts = sorted(set(int(p) for p in pid))
    spg_parts, fem_parts, rigid_parts = [], [], []
    for p in used_parts:
        if p not in parts:
            raise DeckError(f"*ELEMENT_SOLID elements of part {p}: no *PART {p}")
        secid, mid, eosid, hgid, heading = parts[p]
        if secid not in sections:
            raise DeckError(f"*PART {p} ({heading or 'untitled'}): SECID = {secid} has no *SECTION_SOLID_SPG or *SECTION_SOLID")
        if mid not in materials:
            raise DeckError(f"*PART {p} ({heading or 'untitled'}): MID = {mid} is no material spg-jax reads "
                            f"(*MAT_ELASTIC, *MAT_JOHNSON_COOK, *MAT_PLASTIC_KINEMATIC)")
        if type(materials[mid]).__name__ == "MatRigid":
            rigid_parts.append(p)
        elif type(sections[secid]).__name__ == "SectionSolidSpg":
            spg_parts.append(p)
        else:
            fem_parts.append(p)
    if not spg_parts + fem_parts:
        raise DeckError("the deck has no deformable part (*PART with a *SECTION_SOLID_SPG or *SECTION_SOLID section "
                        "and a material other than *MAT_RIGID)")
    if len(rigid_parts) > 1:
        raise DeckError(f"*PART {rigid_parts[0]} and {rigid_parts[1]}: several rigid parts; spg-jax has one tool")
    deformable = spg_parts + fem_parts
    for group, what, same in ((spg_parts, "SPG", (0, 1, 2)), (fem_parts, "finite-element", (0, 1, 2, 3))):
        for p in group[1:]:
            if any(parts[p][i] != parts[group[0]][i] for i in same):
                fields = ", ".join(("SECID", "MID", "EOSID", "HGID")[i] for i in same)
                raise DeckError(f"*PART {p} and *PART {group[0]}: different {fields}; the {what} parts of a scene "
                                f"share one section and material (give them the same {fields}; the SPG and the "
                                f"finite-element parts may differ)")
    section = _section(sections[parts[spg_parts[0]][0]], system, notes) if spg_parts else None
    fem = None
    if fem_parts:
        erosions = _by_id(keywords, ("MatAddErosion",), "mid", "*MAT_ADD_EROSION")
        hourglasses = _by_id(keywords, ("Hourglass",), "hgid", "hourglass")
        secid, fem_mid, _, hgid, heading = parts[fem_parts[0]]
        if hgid and hgid not in hourglasses:
            raise DeckError(f"*PART {fem_parts[0]} ({heading or 'untitled'}): HGID = {hgid} has no *HOURGLASS")
        control = [kw for kw in keywords if type(kw).__name__ == "ControlHourglass"]
        fem = _fem_section(sections[secid], hourglasses.get(hgid) if hgid else None, control[0] if control else None,
                           erosions.get(fem_mid), notes)
    elif any(type(kw).__name__ in ("MatAddErosion", "Hourglass", "ControlHourglass") for kw in keywords):
        notes.append("*MAT_ADD_EROSION and *HOURGLASS act on finite elements; the deck has none (SPG parts fail "
                     "by bond failure, spg.FS): not used")
    material = _part_material(parts, deformable[0], materials, eoses, system, notes)
    fem_material = None
    if spg_parts and fem_parts and parts[fem_parts[0]][1:3] != parts[spg_parts[0]][1:3]:
        own = _part_material(parts, fem_parts[0], materials, eoses, system, notes)
        if own["model"] != material["model"]:
            raise DeckError(f"*PART {fem_parts[0]} (finite elements) and *PART {spg_parts[0]} (SPG): materials of "
                            f"different models ({own['model']}, {material['model']}); a scene's parts share one "
                            f"material model")
        fem_material = {k: v for k, v in own.items() if k not in ("model", "heating", "return_mapping")}

    # the deformable parts' nodes, in node-id order
    use = np.isin(pid, deformable)
    used_nodes = np.unique(conn[use][conn[use] > 0])
    _points(ids, xyz, used_nodes, eid[use], conn[use])  # every one defined by *NODE

    scene = {"name": path.stem, "description": f"imported from the LS-DYNA deck {path.name}" + (f": {title}" if title else ""),
             "geometry": {"shape": "mesh", "path": ""}, "material": material}
    if section is not None:
        scene["spg"] = section
    if fem is not None:
        scene["fem"] = fem
    part_nodes = {p: set(np.unique(conn[pid == p][conn[pid == p] > 0]).tolist()) for p in deformable}
    context = _Context(system, curves, _node_sets(keywords), _part_sets(keywords), part_nodes, used_nodes, notes)
    scene["time"] = _time(keywords, system, notes)
    velocity = _initial_velocity(keywords, context)
    if velocity is not None:
        scene["initial"] = {"velocity": velocity}
    scene["bc"] = _boundary_conditions(keywords, context)
    wall = _wall(keywords, context)
    if wall is not None:
        scene["wall"] = wall
    frames = _frames(keywords, system, scene["time"]["end_time"])
    if frames is not None:  # LS-DYNA's users read d3plot: written next to the VTU frames
        scene["output"] = {"frames": frames, "d3plot": True}
    probes = _databases(keywords, scene, history_nodes, rigid_parts, context)
    if probes:
        scene["probe"] = probes
    tool_mesh = None
    if rigid_parts:
        scene["tool"], tool_mesh = _tool(keywords, rigid_parts[0], ids, xyz, eid, pid, conn, context)
    elif any(type(kw).__name__ in CONTACTS for kw in keywords):
        notes.append("the *CONTACT cards have no rigid tool to act with: not used")

    def body(group):  # (meshio mesh, node ids, element ids) of the parts in group
        mine = np.isin(pid, group)
        node_ids = np.unique(conn[mine][conn[mine] > 0])
        points = _points(ids, xyz, node_ids, eid[mine], conn[mine]) * system.length
        cells, element_ids = _cells(eid[mine], conn[mine], node_ids, points)
        point_data = {f"part:{p}": np.isin(node_ids, conn[pid == p]).astype(np.uint8) for p in group}
        for sid, members in context.node_sets.items():
            point_data[f"node_set:{sid}"] = np.isin(node_ids, sorted(members)).astype(np.uint8)
        order = np.argsort(eid[mine], kind="stable")
        part_of = pid[mine][order][np.searchsorted(eid[mine][order], element_ids)].astype(np.int32)
        mesh = meshio.Mesh(points, [(t, c) for t, c in cells.items()], point_data=point_data,
                           cell_data={"part_id": _split(part_of, cells)})
        return mesh, node_ids, element_ids

    fem_mesh = None
    if fem_parts:
        fem_mesh, _, fem_elements = body(fem_parts)
        hexes = np.sort(fem_mesh.cells_dict.get("hexahedron", np.zeros((0, 8), np.int64)), axis=1)
        bad = np.concatenate([np.any(hexes[:, 1:] == hexes[:, :-1], axis=1),  # repeated nodes
                              np.zeros(fem_elements.size - len(hexes), bool)])  # tetrahedra follow the hexahedra
        if bad.any():
            raise DeckError(f"*ELEMENT_SOLID element {int(fem_elements[bad][0])} of a finite-element part (*SECTION_SOLID): spg-jax's "
                            f"finite elements are 8-node hexahedra with 8 distinct nodes and tetrahedra (other "
                            f"degenerate hexahedra, wedges and pyramids, can be SPG parts)")
    if spg_parts:
        mesh, node_ids, element_ids = body(spg_parts)
    else:  # finite elements only: they are the body
        mesh, node_ids, element_ids = body(fem_parts)
        scene["geometry"]["section"] = "fem"
        fem_mesh = None
    return ImportedDeck(scene, mesh, system, tuple(notes), unknown, node_ids, element_ids, tool_mesh, fem_mesh,
                        fem_material if fem_mesh is not None else None)


def _split(element_ids, cells):
    out, start = [], 0
    for c in cells.values():
        out.append(element_ids[start:start + len(c)])
        start += len(c)
    return out


def _units(keywords, units: str | None) -> UnitSystem:
    declared = [kw for kw in keywords if type(kw).__name__ == "ControlUnits"]
    if units is not None:
        system = parse_units(units)
        if declared:
            raise DeckError(f"the deck declares its units by *CONTROL_UNITS; --units {units!r} would override them "
                            f"(drop one of the two)")
        return system
    if not declared:
        raise DeckError("the deck does not say its units (*CONTROL_UNITS): give them, e.g. --units mm-ms-kg "
                        "(LENGTH-TIME-MASS: 'm-s-kg' is SI, 'mm-s-t' is N and MPa, 'mm-ms-kg' kN and GPa)")
    kw = declared[0]
    text = "-".join(str(_value(kw, f, d)).lower() for f, d in (("length", "m"), ("time", "sec"), ("mass", "kg"),
                                                              ("temp", "k")))
    return parse_units(text)


@dataclasses.dataclass(frozen=True)
class _Context:
    units: UnitSystem
    curves: dict
    node_sets: dict
    part_sets: dict
    part_nodes: dict
    node_ids: np.ndarray
    notes: list

    def node_set_name(self, sid: int, card: str) -> str:
        if sid not in self.node_sets:
            raise DeckError(f"*{card} NSID = {sid}: no *SET_NODE {sid}")
        if not np.isin(self.node_ids, sorted(self.node_sets[sid])).any():
            raise DeckError(f"*{card} NSID = {sid}: set {sid} holds no node of the deformable parts")
        return str(sid)

    def covers_body(self, members) -> bool:
        return bool(np.isin(self.node_ids, sorted(members)).all())


def _time(keywords, units: UnitSystem, notes: list) -> dict:
    term = [kw for kw in keywords if type(kw).__name__ == "ControlTermination"]
    if not term or not _value(term[0], "endtim", 0.0) > 0:
        raise DeckError("*CONTROL_TERMINATION ENDTIM: the deck needs a positive termination time")
    out = {"end_time": float(term[0].endtim) * units.time}
    for kw in keywords:
        if type(kw).__name__ != "ControlTimestep":
            continue
        tssfac = float(_value(kw, "tssfac", 0.0))
        if tssfac > 0:
            _refuse_unless(tssfac <= 1.0, "CONTROL_TIMESTEP", "TSSFAC", tssfac, "must lie in (0, 1]")
            out["safety"] = tssfac
        dt2ms = float(_value(kw, "dt2ms", 0.0))
        _refuse_unless(dt2ms <= 0.0, "CONTROL_TIMESTEP", "DT2MS", dt2ms,
                       "mass scaling of every particle to one step (DT2MS > 0) is not available; DT2MS < 0 adds mass "
                       "only where the step is below TSSFAC x |DT2MS|")
        if dt2ms < 0:
            out["mass_scaling_dt"] = abs(dt2ms) * out.get("safety", 0.9) * units.time
        if _value(kw, "dtinit", 0.0):
            notes.append("*CONTROL_TIMESTEP DTINIT is not used: spg-jax starts at its own critical-step estimate")
    return out


def _initial_velocity(keywords, ctx: _Context):
    """The scene's initial velocity [3] (m/s) of the deck's initial-velocity cards, or None: one
    velocity, the cards together covering every node of the deformable parts."""
    found = []  # (velocity [3] m/s, the deck node ids the card covers)
    for kw in keywords:
        name = type(kw).__name__
        if name == "InitialVelocityGeneration":
            card = "INITIAL_VELOCITY_GENERATION"
            omega = float(_value(kw, "omega", 0.0))
            _refuse_unless(omega == 0.0, card, "OMEGA", omega, "a rotating initial velocity is not available")
            styp, sid = int(_value(kw, "styp", 2)), int(_value(kw, "id", 0))
            if styp == 2:
                parts = {sid} if sid else set(ctx.part_nodes)
            elif styp == 1:
                if sid not in ctx.part_sets:
                    raise DeckError(f"*{card} ID = {sid}: no *SET_PART {sid}")
                parts = ctx.part_sets[sid]
            else:
                parts = None
            members = (set().union(*(ctx.part_nodes.get(p, set()) for p in parts)) if parts is not None
                       else ctx.node_sets.get(sid, set()) if sid else set(ctx.node_ids.tolist()))
            found.append(([float(_value(kw, c, 0.0)) * ctx.units.velocity for c in ("vx", "vy", "vz")], members))
        elif name == "InitialVelocity":
            card = "INITIAL_VELOCITY"
            for f in ("vxr", "vyr", "vzr", "nsidex", "boxid"):
                v = _value(kw, f, 0.0)
                _refuse_unless(v in (0, 0.0), card, f.upper(), v, "not available (one velocity for the whole body)")
            nsid = int(_value(kw, "nsid", 0))
            members = ctx.node_sets.get(nsid, set()) if nsid else set(ctx.node_ids.tolist())
            found.append(([float(_value(kw, c, 0.0)) * ctx.units.velocity for c in ("vx", "vy", "vz")], members))
        elif name == "InitialVelocityNode":
            frame = kw.nodes if hasattr(kw, "nodes") else None
            if frame is None:
                continue
            v = np.asarray(frame[["vx", "vy", "vz"]].fillna(0.0), float)
            _refuse_unless(np.allclose(v, v[:1], rtol=1e-12, atol=0.0), "INITIAL_VELOCITY_NODE", "VX, VY, VZ",
                           "per node", "the scene's initial velocity is one velocity for the whole body")
            found.append(((v[0] * ctx.units.velocity).tolist(), set(np.asarray(frame["nid"], np.int64).tolist())))
    if not found:
        return None
    if any(not np.allclose(f[0], found[0][0]) for f in found[1:]):
        raise DeckError("*INITIAL_VELOCITY: several different initial velocities; the scene has one for the whole body")
    if not ctx.covers_body(set().union(*(f[1] for f in found))):
        raise DeckError("*INITIAL_VELOCITY: the initial-velocity cards leave nodes of the deformable parts at rest; the "
                        "scene's initial velocity is one velocity for the whole body (cover every part)")
    return found[0][0]


_DOFS = {1: "x", 2: "y", 3: "z"}


def _boundary_conditions(keywords, ctx: _Context) -> list:
    """The scene's bc list; node lists of *_NODE cards become node sets of ctx (named
    spc_node_XYZ, motion_node_NID)."""
    bcs = []
    extra_sets = {}
    for kw in keywords:
        name = type(kw).__name__
        if name == "BoundarySpcSet":
            card = f"BOUNDARY_SPC_SET {int(kw.nsid)}"
            cid = int(_value(kw, "cid", 0))
            _refuse_unless(cid == 0, card, "CID", cid, "local coordinate systems are not available")
            fixed = [c for c, f in (("x", "dofx"), ("y", "dofy"), ("z", "dofz")) if int(_value(kw, f, 0)) == 1]
            if any(int(_value(kw, f, 0)) for f in ("dofrx", "dofry", "dofrz")):
                ctx.notes.append(f"*{card}: rotational constraints have no meaning for SPG particles (no rotations)")
            if fixed:
                bcs.append({"name": f"spc_set_{int(kw.nsid)}",
                            "set": {"node_set": ctx.node_set_name(int(kw.nsid), card)}, "fixed": fixed})
        elif name == "BoundarySpcNode":
            frame = kw.nodes
            for _, row in frame.iterrows():
                fixed = [c for c, f in (("x", "dofx"), ("y", "dofy"), ("z", "dofz")) if int(row.get(f) or 0) == 1]
                if fixed and int(row.get("cid") or 0) == 0:
                    key = "spc_node_" + "".join(fixed)
                    extra_sets.setdefault(key, (fixed, set()))[1].add(int(row["nid"]))
                elif int(row.get("cid") or 0):
                    raise DeckError(f"*BOUNDARY_SPC_NODE node {int(row['nid'])} CID = {int(row['cid'])}: "
                                    f"local coordinate systems are not available")
        elif name in ("BoundaryPrescribedMotionSet", "BoundaryPrescribedMotionNode"):
            is_set = name.endswith("Set")
            target = int(kw.nsid if is_set else kw.nid)
            card = f"BOUNDARY_PRESCRIBED_MOTION_{'SET' if is_set else 'NODE'} {target}"
            dof, vad = int(_value(kw, "dof", 0)), int(_value(kw, "vad", 0))
            _refuse_unless(dof in _DOFS, card, "DOF", dof, "spg-jax prescribes x, y or z translations (DOF 1, 2, 3)")
            _refuse_unless(vad == 0, card, "VAD", vad, "spg-jax prescribes velocities (VAD 0)")
            _refuse_unless(float(_value(kw, "birth", 0.0)) == 0.0, card, "BIRTH", _value(kw, "birth"),
                           "prescribed motion starts at t = 0")
            value, ramp, history = _bc_curve(ctx.curves, int(kw.lcid), card, ctx.units, ctx.notes)
            velocity = ["free", "free", "free"]
            velocity[dof - 1] = value * float(_value(kw, "sf", 1.0)) * ctx.units.velocity
            if is_set:
                chosen = {"node_set": ctx.node_set_name(target, card)}
            else:
                key = f"motion_node_{target}"
                extra_sets[key] = (None, {target})
                chosen = {"node_set": key}
            bc = {"name": f"motion_{'set' if is_set else 'node'}_{target}_{_DOFS[dof]}", "set": chosen,
                  "velocity": velocity, "ramp": ramp}
            if history:
                bc["curve"] = history
            death = float(_value(kw, "death", 1e28))
            if death < 1e27:
                bc["stop"] = death * ctx.units.time
            bcs.append(bc)
    for key, (fixed, members) in extra_sets.items():
        ctx.node_sets[key] = members
        if fixed is not None:
            bcs.append({"name": key, "set": {"node_set": key}, "fixed": fixed})
    return bcs


def _wall(keywords, ctx: _Context):
    walls = [kw for kw in keywords if type(kw).__name__ == "RigidwallPlanar"]
    if not walls:
        return None
    if len(walls) > 1:
        raise DeckError("*RIGIDWALL_PLANAR: the scene has one wall; the deck has several")
    kw = walls[0]
    card = "RIGIDWALL_PLANAR"
    for f, ok in (("fric", 0.0), ("offset", 0.0), ("birth", 0.0), ("wvel", 0.0), ("nsidex", 0), ("boxid", 0)):
        v = _value(kw, f, ok)
        _refuse_unless(v == ok, card, f.upper(), v, "not available (spg-jax's wall is fixed and frictionless)")
    death = float(_value(kw, "death", 1e20))
    _refuse_unless(death >= 1e20, card, "DEATH", death, "the wall stays for the whole run")
    nsid = int(_value(kw, "nsid", 0))
    if nsid:
        _refuse_unless(ctx.covers_body(ctx.node_sets.get(nsid, set())), card, "NSID", nsid,
                       "the wall acts on every particle: leave NSID 0 (all nodes)")
    tail = np.array([float(_value(kw, c, 0.0)) for c in ("xt", "yt", "zt")])
    head = np.array([float(_value(kw, c, 0.0)) for c in ("xh", "yh", "zh")])
    normal = head - tail
    _refuse_unless(np.linalg.norm(normal) > 0, card, "XH, YH, ZH", head.tolist(), "the head must differ from the tail")
    return {"enabled": True, "method": "kinematic", "point": (tail * ctx.units.length).tolist(),
            "normal": (normal / np.linalg.norm(normal)).tolist()}


# outward faces of a positively oriented tetrahedron and of a VTK hexahedron (as two triangles each)
_TET_FACES = ((0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3))
_HEX_FACES = ((0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7))


def _boundary_triangles(cells) -> np.ndarray:
    """[T, 3] outward triangles (point indices) of the faces used by one cell only."""
    faces = []
    for kind, conn in cells.items():
        for row in conn:
            if kind == "tetra":
                faces += [tuple(row[list(f)]) for f in _TET_FACES]
            else:
                for a, b, c, d in _HEX_FACES:
                    quad = row[[a, b, c, d]]
                    if len(set(quad.tolist())) == 4:
                        faces += [(quad[0], quad[1], quad[2]), (quad[0], quad[2], quad[3])]
    count = Counter(tuple(sorted(f)) for f in faces)
    return np.asarray([f for f in faces if count[tuple(sorted(f))] == 1], np.int64)


def _tool(keywords, part: int, ids, xyz, eid, pid, conn, ctx: _Context):
    """(scene tool table, meshio triangle mesh in the tool frame) of the rigid part ``part``:
    its boundary surface, its feed and spin (*BOUNDARY_PRESCRIBED_MOTION_RIGID, a translation
    DOF 1-3 and the rotation about the same axis, DOF 5-7, any curves: ``tool.feed_curve``,
    ``tool.rpm_curve``) about the axis through its centre of mass (LS-DYNA turns a rigid body
    about it), and the friction of the deck's contact card."""
    import meshio

    card = f"PART {part}"
    mine = pid == part
    nodes = np.unique(conn[mine][conn[mine] > 0])
    points = _points(ids, xyz, nodes, eid[mine], conn[mine]) * ctx.units.length
    cells, _ = _cells(eid[mine], conn[mine], nodes, points)
    tris = _boundary_triangles(cells)
    if tris.size == 0:
        raise DeckError(f"*{card}: the rigid part's solid elements have no boundary surface")
    motion = {}  # "translation" | "rotation": (axis 0-2, peak in SI, history)
    for kw in keywords:
        if type(kw).__name__ != "BoundaryPrescribedMotionRigid" or int(_value(kw, "pid", 0)) != part:
            continue
        bcard = f"BOUNDARY_PRESCRIBED_MOTION_RIGID {part}"
        dof, vad = int(_value(kw, "dof", 0)), int(_value(kw, "vad", 0))
        _refuse_unless(vad == 0, bcard, "VAD", vad, "the tool's motion is prescribed as velocities (VAD 0)")
        _refuse_unless(dof in (1, 2, 3, 5, 6, 7), bcard, "DOF", dof, "spg-jax's tool feeds along its spindle axis "
                       "(DOF 1, 2, 3: x, y, z) and spins about it (DOF 5, 6, 7)")
        _refuse_unless(float(_value(kw, "birth", 0.0)) == 0.0, bcard, "BIRTH", _value(kw, "birth"),
                       "the tool's motion is prescribed from t = 0 (write the rest as a curve)")
        _refuse_unless(float(_value(kw, "death", 1e28)) >= 1e27, bcard, "DEATH", _value(kw, "death"),
                       "the tool's motion is prescribed for the whole run (write a stop as a curve that falls to 0)")
        kind = "translation" if dof <= 3 else "rotation"
        _refuse_unless(kind not in motion, bcard, "DOF", dof, f"the tool has one {kind}; the deck prescribes two")
        peak, history = _history(ctx.curves, int(kw.lcid), f"{bcard} DOF {dof}", ctx.units, ctx.notes)
        scale = ctx.units.velocity if kind == "translation" else 1.0 / ctx.units.time
        motion[kind] = ((dof - 1) % 4, peak * float(_value(kw, "sf", 1.0)) * scale, history)
    axes = {m[0] for m in motion.values()}
    if not motion or len(axes) > 1:
        raise DeckError(f"*BOUNDARY_PRESCRIBED_MOTION_RIGID: the rigid part {part} needs a feed along an axis (DOF "
                        f"1, 2 or 3) and/or a spin about it (DOF 5, 6 or 7, the same axis); got "
                        f"{ {k: 'xyz'[m[0]] for k, m in motion.items()} or 'none'}")
    axis_index = axes.pop()
    velocity = motion.get("translation", (axis_index, 0.0, []))[1]
    # the spindle axis points from the tip into the tool: the feed moves the tool along -axis
    axis = np.zeros(3)
    axis[axis_index] = -1.0 if velocity > 0 else 1.0
    centre = _centre_of_volume(cells, points)
    along = (points - centre) @ axis
    tip = centre + axis * along.min()
    frame = frame_from_axis(axis)
    omega = motion.get("rotation", (axis_index, 0.0, []))[1] * axis[axis_index]  # right-handed about axis
    friction = {}
    contacts = [kw for kw in keywords if type(kw).__name__ in CONTACTS]
    if len(contacts) > 1:
        raise DeckError(f"*CONTACT: {len(contacts)} contact cards; spg-jax has one contact, the tool's: keep one")
    if contacts:
        c = contacts[0]
        friction = {"FS": float(_value(c, "fs", 0.0)), "FD": float(_value(c, "fd", 0.0)),
                    "DC": float(_value(c, "dc", 0.0)) * ctx.units.time / ctx.units.length,
                    "VC": float(_value(c, "vc", 0.0)) * ctx.units.stress}
        if friction["FD"] == 0.0:
            friction["FD"] = friction["FS"]
        ctx.notes.append(f"*{_keyword_name(c)}: its friction (FS, FD, DC, VC) with spg-jax's penalty contact of the tool "
                         f"(tool.alpha, tool.margin: spg-jax's defaults)")
    else:
        ctx.notes.append("no *CONTACT card: the tool's contact is frictionless")
    tool = {"enabled": True, "shape": "mesh", "path": "", "origin": tip.tolist(), "axis": axis.tolist(),
            "rpm": omega * 60.0 / (2.0 * math.pi), "feed": abs(velocity), **friction}
    for kind, key in (("translation", "feed_curve"), ("rotation", "rpm_curve")):
        if motion.get(kind, (0, 0.0, []))[2]:
            tool[key] = motion[kind][2]
    return tool, meshio.Mesh((points - tip) @ frame, [("triangle", tris)])


def _centre_of_volume(cells, points) -> np.ndarray:
    """[3] the volume centroid of tetrahedra and hexahedra (each hexahedron as its corners' mean
    with its volume), m."""
    weights, centres = [], []
    for kind, conn in cells.items():
        x = points[conn]
        weights.append(np.abs(np.linalg.det(x[:, 1:4] - x[:, :1]) / 6.0) if kind == "tetra" else hex_volumes(x))
        centres.append(x.mean(axis=1))
    w, c = np.concatenate(weights), np.concatenate(centres)
    return (w[:, None] * c).sum(axis=0) / w.sum()


def _databases(keywords, scene: dict, history_nodes: list, rigid_parts: list, ctx: _Context) -> list:
    """The probes the deck's *DATABASE_SPCFORC and *DATABASE_NODOUT (with
    *DATABASE_HISTORY_NODE) ask for, and a note for each ASCII output: spg-jax's history.csv
    holds its quantities at every step, finer than any DT."""
    probes = []
    present = {type(kw).__name__: kw for kw in keywords if type(kw).__name__ in ASCII_DATABASES}
    for name, kw in present.items():
        card = "DATABASE_" + name[len("Database"):].upper()
        dt = float(_value(kw, "dt", 0.0)) * ctx.units.time
        if (name == "DatabaseRcforc" and not rigid_parts) or (name == "DatabaseRwforc" and "wall" not in scene):
            ctx.notes.append(f"*{card}: the deck has no {'tool' if name == 'DatabaseRcforc' else 'rigid wall'}: "
                             f"nothing to write")
            continue
        ctx.notes.append(f"*{card} (DT {dt:.4g} s): history.csv has {ASCII_DATABASES[name]} at every step")
    if "DatabaseSpcforc" in present:
        for bc in scene["bc"]:
            probes += [{"name": f"{bc['name']}_reaction_{c}_N", "set": bc["set"], "quantity": "reaction_force",
                        "component": c} for c in bc.get("fixed", [])]
    if history_nodes and "DatabaseNodout" not in present:
        ctx.notes.append("*DATABASE_HISTORY_NODE without *DATABASE_NODOUT: LS-DYNA writes no node history; "
                         "no probes added")
    elif history_nodes:
        for nid in dict.fromkeys(history_nodes):
            if not np.isin(nid, ctx.node_ids):
                raise DeckError(f"*DATABASE_HISTORY_NODE node {nid}: no node of the deformable parts")
            key = f"history_node_{nid}"
            ctx.node_sets[key] = {nid}
            for quantity, unit in (("displacement", "m"), ("velocity", "m_s")):
                probes += [{"name": f"node_{nid}_{quantity}_{c}_{unit}", "set": {"node_set": key},
                            "quantity": quantity, "component": c} for c in "xyz"]
    return probes


def _frames(keywords, units: UnitSystem, end_time: float):
    for kw in keywords:
        if type(kw).__name__ == "DatabaseBinaryD3Plot":
            dt = float(_value(kw, "dt", 0.0)) * units.time
            if dt > 0:
                return max(1, int(round(end_time / dt)))
    return None


# ----------------------------------------------------------------------------- writing


def write_scene(imported: ImportedDeck, out_toml) -> list:
    """Write the scene ``out_toml``, its mesh ``<stem>_mesh.vtu``, the finite-element parts'
    mesh ``<stem>_fem.vtu`` (a [[part]] named ``FEM_PART``) and the tool's surface
    ``<stem>_tool.stl`` beside it (the scene names them relative to itself); returns the paths
    written."""
    import meshio
    import tomli_w

    out_toml = Path(out_toml)
    out_toml.parent.mkdir(parents=True, exist_ok=True)
    mesh_path = out_toml.with_name(out_toml.stem + "_mesh.vtu")
    meshio.write(str(mesh_path), imported.mesh, binary=True)
    scene = dict(imported.scene)
    scene["geometry"] = dict(scene["geometry"], path=mesh_path.name)
    written = [out_toml, mesh_path]
    if imported.fem_mesh is not None:
        fem_path = out_toml.with_name(out_toml.stem + "_fem.vtu")
        meshio.write(str(fem_path), imported.fem_mesh, binary=True)
        scene["part"] = [{"name": FEM_PART, "section": "fem", "shape": "mesh", "path": fem_path.name}]
        if imported.fem_material:
            scene["part"][0]["material"] = dict(imported.fem_material)
        written.append(fem_path)
    if imported.tool_mesh is not None:
        tool_path = out_toml.with_name(out_toml.stem + "_tool.stl")
        meshio.write(str(tool_path), imported.tool_mesh, file_format="stl")
        scene["tool"] = dict(scene["tool"], path=tool_path.name)
        written.append(tool_path)
    header = ["# Imported by spg-jax from an LS-DYNA keyword deck; `spg-jax run` runs it.",
              f"# Units: the deck's {imported.units.name}, converted to SI (m, s, kg, N, Pa)."]
    header += [f"# note: {n}" for n in imported.notes]
    if imported.not_understood:
        header.append("# not understood (ignored): " + ", ".join(f"*{k}" for k in sorted(imported.not_understood)))
    out_toml.write_text("\n".join(header) + "\n" + tomli_w.dumps(scene), encoding="utf-8")
    return written
