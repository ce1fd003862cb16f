"""A generated, rigged humanoid body: template and ground-truth poses without downloaded data.

The body is an implicit surface: a smooth union of tapered capsules and
ellipsoids laid around a skeleton (metres, 1.745 m tall, A-pose). Axes follow
SMPL/FAUST: **x = the subject's left, y = up, z = forward** (the subject
faces +z), soles at y = 0.

Meshing: marching tetrahedra (Kuhn/Freudenthal split of a regular grid, so
the output is manifold by construction) of the left half x >= 0 of the
exactly symmetric body, isotropic remeshing of that half with pymeshlab, then
gluing it to its mirror image along x = 0. The template therefore has exactly
mirror-symmetric connectivity, which makes :func:`symmetry_map` an
involution; a small deliberate asymmetry (a 6 % thicker right, i.e.
dominant, arm) is added last by projecting the vertices onto the final
implicit surface, so the body is approximately, not exactly, bilaterally
symmetric, like a person.

Posing: linear blend skinning (LBS) with smooth weights derived from the
distance to the bones. A posed mesh keeps the rest mesh's vertex count and
order, so vertex i of any pose corresponds to vertex i of the rest template:
ground truth by construction. Pose rotations are given per joint in the
joint's *rest* frame, which is aligned with the world axes. The named poses
use moderate, twist-free rotations (no candy-wrapper collapse); some of them
make limbs touch the body on purpose.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from scanmatch.errors import InputError
from scanmatch.mesh import Mesh, connected_component_labels, vertex_adjacency

__all__ = [
    "Skeleton",
    "JOINT_NAMES",
    "PART_NAMES",
    "POSE_NAMES",
    "rest_body",
    "pose_body",
    "posed_joints",
    "named_pose",
    "symmetry_map",
    "variant_correspondence",
    "skinning_weights",
    "body_sdf",
]

# --------------------------------------------------------------------------- #
# Skeleton (rest pose, metres)
# --------------------------------------------------------------------------- #

_ARM_DROP_DEG = 40.0  # A-pose: arms 40 degrees below horizontal, well clear of the hips
_ARM_DIR = np.array([np.cos(np.radians(_ARM_DROP_DEG)), -np.sin(np.radians(_ARM_DROP_DEG)), 0.0])
_UPPER_ARM, _FOREARM, _HAND = 0.285, 0.255, 0.18


def _left_side_joints() -> dict[str, np.ndarray]:
    shoulder = np.array([0.185, 1.43, -0.015])
    elbow = shoulder + _UPPER_ARM * _ARM_DIR
    wrist = elbow + _FOREARM * _ARM_DIR
    return {
        "left_hip": np.array([0.09, 0.93, 0.0]),
        "left_knee": np.array([0.105, 0.51, 0.01]),
        "left_ankle": np.array([0.115, 0.085, -0.02]),
        "left_toe": np.array([0.125, 0.02, 0.17]),
        "left_shoulder": shoulder,
        "left_elbow": elbow,
        "left_wrist": wrist,
        "left_hand_tip": wrist + _HAND * _ARM_DIR,
    }


def _build_joint_table() -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    centre = {
        "pelvis": ((0.0, 0.96, 0.0), None),
        "spine": ((0.0, 1.10, -0.005), "pelvis"),
        "chest": ((0.0, 1.30, -0.01), "spine"),
        "neck": ((0.0, 1.49, -0.015), "chest"),
        "head": ((0.0, 1.58, 0.0), "neck"),
        "head_top": ((0.0, 1.75, 0.0), "head"),
    }
    limb_parent = {"hip": "pelvis", "knee": "hip", "ankle": "knee", "toe": "ankle",
                   "shoulder": "chest", "elbow": "shoulder", "wrist": "elbow", "hand_tip": "wrist"}
    table: list[tuple[str, np.ndarray, str | None]] = [
        (n, np.array(p, float), par) for n, (p, par) in centre.items()]
    left = _left_side_joints()
    for side, sign in (("left", 1.0), ("right", -1.0)):
        for part, par in limb_parent.items():
            pos = left[f"left_{part}"] * np.array([sign, 1.0, 1.0])
            parent = par if par in centre else f"{side}_{par}"
            table.append((f"{side}_{part}", pos, parent))
    names = tuple(t[0] for t in table)
    parents = np.array([-1 if t[2] is None else names.index(t[2]) for t in table], dtype=np.int64)
    return names, parents, np.stack([t[1] for t in table])


JOINT_NAMES, _PARENTS, _REST_JOINTS = _build_joint_table()
_LEAVES = frozenset(n for i, n in enumerate(JOINT_NAMES) if i not in set(_PARENTS.tolist()))

#: The body part rigidly attached to each posable joint (what rotating it moves).
PART_NAMES: dict[str, str] = {
    "pelvis": "hips", "spine": "abdomen", "chest": "chest", "neck": "neck", "head": "head",
    **{f"{s}_{j}": f"{s}_{p}" for s in ("left", "right") for j, p in (
        ("hip", "thigh"), ("knee", "shin"), ("ankle", "foot"), ("shoulder", "upper_arm"),
        ("elbow", "forearm"), ("wrist", "hand"))},
}


@dataclass(frozen=True)
class Skeleton:
    """Joint hierarchy and skinning weights of a body mesh.

    Attributes:
        names: (J,) joint names; leaves (``head_top``, ``*_hand_tip``,
            ``*_toe``) are end points that own no body part.
        parents: (J,) int64 parent index, -1 for the root (``pelvis``).
        joints: (J, 3) float64 rest positions, metres.
        weights: (n, J) float64 LBS weights of the rest mesh's vertices; rows
            sum to 1, at most 4 non-zeros per row; column j moves with joint j.
    """

    names: tuple[str, ...]
    parents: np.ndarray
    joints: np.ndarray
    weights: np.ndarray = field(repr=False)

    def index(self, name: str) -> int:
        """Index of joint ``name``; raises ``InputError`` listing the valid names."""
        try:
            return self.names.index(name)
        except ValueError:
            raise InputError(f"unknown joint {name!r}; valid joints: "
                             f"{', '.join(n for n in self.names if n not in _LEAVES)}") from None

    @property
    def labels(self) -> np.ndarray:
        """(n,) int64 dominant joint of each vertex (argmax of its weights)."""
        return np.argmax(self.weights, axis=1).astype(np.int64)

    def part_mask(self, *joint_names: str) -> np.ndarray:
        """(n,) bool: vertices whose dominant joint is one of ``joint_names``."""
        idx = [self.index(n) for n in joint_names]
        return np.isin(self.labels, idx)


# --------------------------------------------------------------------------- #
# Implicit body
# --------------------------------------------------------------------------- #

def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum (Quilez): min(a, b) with a fillet of size ~k."""
    if k <= 0:
        return np.minimum(a, b)
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def _sd_capsule(p: np.ndarray, a: np.ndarray, b: np.ndarray, ra: float, rb: float) -> np.ndarray:
    """Approximate distance (m) to a capsule from a (radius ra) to b (radius rb); (N,)."""
    ba = b - a
    t = np.clip(((p - a) @ ba) / (ba @ ba), 0.0, 1.0)
    return np.linalg.norm(p - a - t[:, None] * ba, axis=1) - (ra + t * (rb - ra))


def _sd_ellipsoid(p: np.ndarray, c: np.ndarray, radii: np.ndarray,
                  axes: np.ndarray | None = None) -> np.ndarray:
    """Approximate distance (m) to an ellipsoid (Quilez's bound); (N,).

    ``axes`` (3, 3): its columns are the ellipsoid's principal directions.
    """
    q = p - c
    if axes is not None:
        q = q @ axes
    k0 = np.linalg.norm(q / radii, axis=1)
    k1 = np.linalg.norm(q / (radii * radii), axis=1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)


_FAR = 1.0    # SDF value where no primitive is near (m): only its sign matters
_BAND = 0.05  # distance from the surface within which body_sdf is exact (m)


@dataclass(frozen=True)
class _Prim:
    kind: str              # "capsule" or "ellipsoid"
    params: tuple          # capsule (a, b, ra, rb); ellipsoid (centre, radii, axes or None)
    blend: float           # smooth-union fillet size, m
    region: str            # "torso", "head", "arms" or "legs": girth variation group
    lo: np.ndarray         # bounding box (without the fillet), for culling
    hi: np.ndarray


def _capsule(a, b, ra, rb, blend, region) -> _Prim:
    a, b = np.asarray(a, float), np.asarray(b, float)
    r = max(ra, rb)
    return _Prim("capsule", (a, b, float(ra), float(rb)), blend, region,
                 np.minimum(a, b) - r, np.maximum(a, b) + r)


def _ellipsoid(c, radii, blend, region, axes=None) -> _Prim:
    c, radii = np.asarray(c, float), np.asarray(radii, float)
    ext = radii if axes is None else np.abs(np.asarray(axes)) @ radii  # rotated box bounds
    return _Prim("ellipsoid", (c, radii, None if axes is None else np.asarray(axes, float)),
                 blend, region, c - ext, c + ext)


def _scaled(pr: _Prim, s: float, girth: float) -> _Prim:
    """The primitive with positions scaled by ``s`` and radii by ``s * girth``."""
    if pr.kind == "capsule":
        a, b, ra, rb = pr.params
        return _capsule(a * s, b * s, ra * s * girth, rb * s * girth, pr.blend * s, pr.region)
    c, radii, axes = pr.params
    return _ellipsoid(c * s, radii * s * girth, pr.blend * s, pr.region, axes)


def _limb_prims(sign: float, arm_girth: float) -> list[_Prim]:
    """Primitives of one side (sign +1: left, -1: right), in blending order."""
    m = np.array([sign, 1.0, 1.0])
    j = {k: v * m for k, v in _left_side_joints().items()}
    d = _ARM_DIR * m
    palm_normal = np.cross(np.array([0.0, 0.0, 1.0]), d)  # in the arm's vertical plane
    palm_normal /= np.linalg.norm(palm_normal)
    hand_axes = np.stack([d, np.array([0.0, 0.0, 1.0]), palm_normal], axis=1)
    g = arm_girth
    wrist = j["left_wrist"]
    return [
        _capsule(j["left_hip"] + np.array([0, 0.02, 0]), j["left_knee"], 0.085, 0.052, 0.04, "legs"),
        _ellipsoid(j["left_hip"] * np.array([1.15, 1, 1]) + np.array([0, -0.14, 0.005]),
                   [0.07, 0.16, 0.075], 0.03, "legs"),  # thigh muscle
        _capsule(j["left_knee"], j["left_ankle"], 0.05, 0.033, 0.02, "legs"),
        _ellipsoid(j["left_knee"] + np.array([0.0, -0.15, -0.02]), [0.048, 0.11, 0.05], 0.03,
                   "legs"),  # calf
        _ellipsoid(np.array([0.118 * sign, 0.035, 0.055]), [0.043, 0.035, 0.125], 0.03,
                   "legs"),  # foot
        _capsule(j["left_shoulder"], j["left_elbow"], 0.05 * g, 0.039 * g, 0.03, "arms"),
        _ellipsoid(j["left_shoulder"] + 0.03 * d + np.array([0, 0.01, 0]),
                   np.array([0.06, 0.055, 0.055]) * g, 0.03, "arms"),  # deltoid
        _capsule(j["left_elbow"], wrist, 0.039 * g, 0.027 * g, 0.015, "arms"),
        _ellipsoid(j["left_elbow"] + 0.08 * d, [0.085, 0.045 * g, 0.045 * g], 0.02, "arms",
                   axes=hand_axes),  # forearm muscle
        _ellipsoid(wrist + 0.085 * d, [0.088, 0.046, 0.02], 0.02, "arms", axes=hand_axes),  # hand
        _capsule(wrist + 0.03 * d + np.array([0, 0, 0.03]),
                 wrist + 0.085 * d + np.array([0, 0, 0.075]) - 0.012 * palm_normal,
                 0.016, 0.013, 0.012, "arms"),  # thumb
    ]


def _shape_factors(seed: int) -> tuple[float, dict[str, float]]:
    """Height scale and per-region girth factors of body variant ``seed`` (0: all 1)."""
    regions = ("torso", "head", "arms", "legs")
    if seed == 0:
        return 1.0, dict.fromkeys(regions, 1.0)
    rng = np.random.default_rng(seed)
    return float(rng.uniform(0.94, 1.06)), {r: float(rng.uniform(0.9, 1.12)) for r in regions}


@functools.lru_cache(maxsize=8)
def _body_prims(asymmetric: bool, seed: int) -> tuple[_Prim, ...]:
    """All primitives; ``asymmetric`` thickens the right (dominant) arm by 6 %."""
    core = [
        _ellipsoid([0, 0.935, -0.005], [0.165, 0.12, 0.105], 0.0, "torso"),      # pelvis
        _ellipsoid([0, 1.10, 0.0], [0.135, 0.15, 0.09], 0.06, "torso"),           # waist
        _ellipsoid([0, 1.08, 0.03], [0.11, 0.09, 0.07], 0.04, "torso"),           # belly
        _ellipsoid([0, 1.29, -0.005], [0.155, 0.16, 0.10], 0.06, "torso"),        # ribcage
        _capsule([-0.15, 1.405, -0.02], [0.15, 1.405, -0.02], 0.06, 0.06, 0.05, "torso"),
        _capsule([0, 1.44, -0.02], [0, 1.57, -0.005], 0.052, 0.05, 0.04, "head"),  # neck
        _ellipsoid([0, 1.635, 0.005], [0.076, 0.11, 0.095], 0.04, "head"),       # skull
        _ellipsoid([0, 1.57, 0.035], [0.056, 0.05, 0.06], 0.03, "head"),         # jaw
        _ellipsoid([0, 1.615, 0.097], [0.012, 0.022, 0.02], 0.012, "head"),      # nose
    ]
    for sign in (1.0, -1.0):
        core += [
            _ellipsoid([0.065 * sign, 0.90, -0.05], [0.08, 0.09, 0.07], 0.04, "torso"),  # buttock
            _ellipsoid([0.07 * sign, 1.33, 0.055], [0.075, 0.065, 0.05], 0.04, "torso"),  # pectoral
            _ellipsoid([0.076 * sign, 1.63, -0.005], [0.012, 0.028, 0.018], 0.012, "head"),  # ear
        ]
    for sign in (1.0, -1.0):
        core += _limb_prims(sign, 1.06 if (asymmetric and sign < 0) else 1.0)
    s, girth = _shape_factors(seed)
    return tuple(_scaled(p, s, girth[p.region]) for p in core)


def body_sdf(points: np.ndarray, *, asymmetric: bool = True, seed: int = 0) -> np.ndarray:
    """Approximate signed distance (m, negative inside) of the rest body.

    Args:
        points: (N, 3) float positions, metres, in the rest frame.
        asymmetric: include the small left/right asymmetry of the template.
        seed: body-shape variant (0 = the canonical body, see :func:`rest_body`).

    Returns:
        (N,) float64; a smooth function (Lipschitz constant about 1) whose
        zero level set is the body. Exact enough within ~5 cm of the surface;
        farther away only the sign is meaningful.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    x, y, z = np.ascontiguousarray(p.T)
    d = np.full(len(p), _FAR)
    for pr in _body_prims(asymmetric, seed):
        # Beyond its fillet a primitive leaves the smooth union unchanged near
        # the surface, so it is evaluated only inside its padded box.
        lo, hi = pr.lo - (pr.blend + _BAND), pr.hi + (pr.blend + _BAND)
        idx = np.flatnonzero((x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1])
                             & (z >= lo[2]) & (z <= hi[2]))
        if idx.size == 0:
            continue
        q = p[idx]
        di = _sd_capsule(q, *pr.params) if pr.kind == "capsule" else _sd_ellipsoid(q, *pr.params)
        d[idx] = _smin(d[idx], di, pr.blend)
    return d


def _sdf_gradient(points: np.ndarray, asymmetric: bool, seed: int,
                  eps: float = 1e-5) -> np.ndarray:
    """(N, 3) central-difference gradient of :func:`body_sdf`."""
    g = np.empty_like(points)
    for ax in range(3):
        dp = np.zeros(3)
        dp[ax] = eps
        g[:, ax] = (body_sdf(points + dp, asymmetric=asymmetric, seed=seed)
                    - body_sdf(points - dp, asymmetric=asymmetric, seed=seed)) / (2 * eps)
    return g


def _project_to_surface(v: np.ndarray, asymmetric: bool, seed: int,
                        iterations: int = 4) -> np.ndarray:
    """Newton steps onto the zero level set: v -= f grad / |grad|^2; (n, 3)."""
    v = v.copy()
    for _ in range(iterations):
        f = body_sdf(v, asymmetric=asymmetric, seed=seed)
        g = _sdf_gradient(v, asymmetric, seed)
        step = f / np.maximum((g * g).sum(axis=1), 1e-12)
        v -= np.clip(step, -0.01, 0.01)[:, None] * g  # bounded: never jump across thin parts
    return v


# --------------------------------------------------------------------------- #
# Marching tetrahedra
# --------------------------------------------------------------------------- #

def _marching_tetrahedra(values: np.ndarray, origin: np.ndarray,
                         h: float) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate the zero level set of a sampled scalar field.

    Each grid cube is split into the 6 tetrahedra around its main diagonal
    (Kuhn/Freudenthal): the split is consistent across neighbouring cubes,
    so with no sample exactly zero the output is a manifold whose boundary
    lies only on the grid's outer faces. Triangles face increasing values.

    Args:
        values: (nx, ny, nz) float samples; negative = inside.
        origin: (3,) position of sample (0, 0, 0); h: grid spacing.

    Returns:
        vertices (v, 3) float64, faces (f, 3) int64.
    """
    f = np.where(values == 0, 1e-12, values).astype(np.float64)  # zero samples break manifoldness
    nx, ny, nz = f.shape
    inside = f < 0
    # Active cubes: corners of mixed sign.
    c = [inside[dx:nx - 1 + dx, dy:ny - 1 + dy, dz:nz - 1 + dz]
         for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)]
    any_in = np.logical_or.reduce(c)
    all_in = np.logical_and.reduce(c)
    ci, cj, ck = np.nonzero(any_in & ~all_in)
    base = (ci * ny + cj) * nz + ck
    # Corner code b: bit 0 = +x, bit 1 = +y, bit 2 = +z.
    offs = np.array([((b & 1) * ny + ((b >> 1) & 1)) * nz + ((b >> 2) & 1) for b in range(8)])
    tets = np.array([[0, 1 << a, (1 << a) | (1 << b), 7]
                     for a, b in ((0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1))])
    gid = (base[:, None, None] + offs[tets][None]).reshape(-1, 4)  # (T, 4) flat sample ids
    fv = f.ravel()[gid]
    ins = fv < 0
    cnt = ins.sum(axis=1)
    keep = (cnt > 0) & (cnt < 4)
    gid, fv, ins, cnt = gid[keep], fv[keep], ins[keep], cnt[keep]
    order = np.argsort(~ins, axis=1, kind="stable")  # inside corners first
    g = np.take_along_axis(gid, order, axis=1)

    edges: list[np.ndarray] = []   # (k, 3, 2) sample pairs per triangle
    ref: list[np.ndarray] = []     # an inside sample of each triangle's tet
    one = cnt == 1
    e = g[one]
    edges.append(np.stack([e[:, [0, 1]], e[:, [0, 2]], e[:, [0, 3]]], axis=1))
    ref.append(e[:, 0])
    three = cnt == 3
    e = g[three]
    edges.append(np.stack([e[:, [0, 3]], e[:, [1, 3]], e[:, [2, 3]]], axis=1))
    ref.append(e[:, 0])
    two = cnt == 2
    e = g[two]
    q = [e[:, [0, 2]], e[:, [0, 3]], e[:, [1, 3]], e[:, [1, 2]]]  # quad, cyclic order
    edges.append(np.stack([q[0], q[1], q[2]], axis=1))
    edges.append(np.stack([q[0], q[2], q[3]], axis=1))
    ref += [e[:, 0], e[:, 0]]
    edges_all = np.concatenate(edges)            # (F, 3, 2)
    ref_all = np.concatenate(ref)

    n_samples = f.size
    lo = np.minimum(edges_all[..., 0], edges_all[..., 1])
    hi = np.maximum(edges_all[..., 0], edges_all[..., 1])
    keys, inv = np.unique((lo * n_samples + hi).ravel(), return_inverse=True)
    faces = inv.reshape(-1, 3).astype(np.int64)
    a, b = keys // n_samples, keys % n_samples
    fa, fb = f.ravel()[a], f.ravel()[b]
    # Clipping keeps vertices off the samples, so no triangle collapses to a point.
    t = np.clip(fa / (fa - fb), 0.02, 0.98)

    def pos(idx: np.ndarray) -> np.ndarray:
        i, rem = np.divmod(idx, ny * nz)
        j, k = np.divmod(rem, nz)
        return origin + h * np.stack([i, j, k], axis=-1).astype(np.float64)

    pa, pb = pos(a), pos(b)
    verts = pa + t[:, None] * (pb - pa)
    tri = verts[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    # The inside sample lies on the negative side of the triangle's plane.
    flip = np.einsum("ij,ij->i", normal, tri.mean(axis=1) - pos(ref_all)) < 0
    faces[flip] = faces[flip][:, ::-1]
    return verts, faces


def _sample_grid(lo: np.ndarray, hi: np.ndarray, h: float, asymmetric: bool, seed: int,
                 block: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """:func:`body_sdf` on the grid ``lo + h * (i, j, k)`` covering [lo, hi].

    Only blocks of ``block**3`` samples near the surface are evaluated
    exactly; the others get their centre's value, whose sign is right
    because the SDF is about 1-Lipschitz (a factor 2 of slack is kept).

    Returns:
        values (nx, ny, nz) float64 and the grid origin (3,) (= ``lo``).
    """
    n = np.ceil((hi - lo) / h).astype(int) + 1
    nb = -(-n // block)
    n = nb * block
    centres = lo + h * (np.stack(np.meshgrid(*[np.arange(k) for k in nb], indexing="ij"),
                                 -1).reshape(-1, 3) * block + (block - 1) / 2)
    dc = body_sdf(centres, asymmetric=asymmetric, seed=seed)
    near = np.abs(dc) < 2.0 * (block * h * np.sqrt(3) / 2) + 2 * h
    vals = np.repeat(np.repeat(np.repeat(dc.reshape(nb), block, 0), block, 1), block, 2)
    bi = np.stack(np.nonzero(near.reshape(nb)), -1)              # (b, 3) active blocks
    local = np.stack(np.meshgrid(*[np.arange(block)] * 3, indexing="ij"), -1).reshape(-1, 3)
    idx = (bi[:, None, :] * block + local[None]).reshape(-1, 3)   # (b * block^3, 3)
    vals[idx[:, 0], idx[:, 1], idx[:, 2]] = body_sdf(lo + h * idx, asymmetric=asymmetric,
                                                     seed=seed)
    return vals, lo


# --------------------------------------------------------------------------- #
# Meshing
# --------------------------------------------------------------------------- #

_GRID_STEP = 0.008   # marching resolution (m): resolves the 2.4 cm thumb and the ears


def _half_body(target_edge: float, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Isotropic mesh of the symmetric body's half x >= 0, open along x = 0.

    Returns:
        vertices (n, 3), faces (m, 3) and the (n,) bool mask of the vertices
        on the cut (their x is exactly 0).
    """
    import pymeshlab  # heavy import, only needed when a body is built

    prims = _body_prims(False, seed)
    lo = np.min([p.lo for p in prims], axis=0) - 3 * _GRID_STEP
    hi = np.max([p.hi for p in prims], axis=0) + 3 * _GRID_STEP
    lo[0] = 0.0  # the grid starts on the symmetry plane, so the cut lies exactly on it
    values, origin = _sample_grid(lo, hi, _GRID_STEP, False, seed)
    v, f = _marching_tetrahedra(values, origin, _GRID_STEP)

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(v, f))
    # featuredeg=180: the body has no creases; the cut is kept as a border.
    # checksurfdist=False: 10x faster, and we project onto the SDF afterwards.
    ms.meshing_isotropic_explicit_remeshing(iterations=6, targetlen=pymeshlab.PureValue(target_edge),
                                            featuredeg=180.0, checksurfdist=False)
    m = ms.current_mesh()
    v = np.array(m.vertex_matrix(), dtype=np.float64)
    f = np.array(m.face_matrix(), dtype=np.int64)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(e, axis=0, return_counts=True)
    on_cut = np.zeros(len(v), dtype=bool)
    on_cut[uniq[counts == 1].ravel()] = True
    v[on_cut, 0] = 0.0
    return v, f, on_cut


def _mirror_halves(v: np.ndarray, f: np.ndarray, on_cut: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Glue a half mesh (x >= 0) to its mirror image along the cut x = 0.

    Vertex order of the result: the half's other vertices (left, x > 0), then
    the cut vertices (x = 0), then the mirrored copies in the same order as the
    first block, so the mirror of vertex i < k is vertex i + k + c.
    """
    inner = np.flatnonzero(~on_cut)
    cut = np.flatnonzero(on_cut)
    k, c = len(inner), len(cut)
    left_id = np.empty(len(v), dtype=np.int64)
    left_id[inner] = np.arange(k)
    left_id[cut] = k + np.arange(c)
    right_id = left_id.copy()
    right_id[inner] += k + c
    verts = np.vstack([v[inner], v[cut], v[inner] * np.array([-1.0, 1.0, 1.0])])
    faces = np.vstack([left_id[f], right_id[f][:, ::-1]])  # mirroring flips orientation
    return verts, faces


def _relax(v: np.ndarray, f: np.ndarray, iterations: int, seed: int) -> np.ndarray:
    """Tangential Laplacian relaxation, each step reprojected onto the symmetric SDF.

    Evens out the triangles along the glued cut, which the remesher kept fixed.
    Symmetric positions on symmetric connectivity stay symmetric.
    """
    adj = vertex_adjacency(len(v), f)
    deg = np.asarray(adj.sum(axis=1)).ravel()
    for _ in range(iterations):
        lap = (adj @ v) / deg[:, None] - v
        n = _sdf_gradient(v, False, seed)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        lap -= (lap * n).sum(axis=1, keepdims=True) * n
        v = _project_to_surface(v + 0.5 * lap, False, seed, iterations=2)
    return v


def _check_sphere_topology(v: np.ndarray, f: np.ndarray) -> None:
    """Raise RuntimeError unless (v, f) is one closed, oriented, genus-0 manifold."""
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    undirected, counts = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)
    n_comp, _ = connected_component_labels(len(v), f)
    ok = (np.all(counts == 2) and len(np.unique(directed, axis=0)) == len(directed)
          and n_comp == 1 and len(v) - len(undirected) + len(f) == 2)
    if not ok:  # a bug, not a user error: the primitives must keep the body genus 0
        raise RuntimeError("humanoid meshing produced a non-spherical surface "
                           f"(V={len(v)}, E={len(undirected)}, F={len(f)}, components={n_comp})")


@functools.lru_cache(maxsize=4)
def _build_body(target_vertices: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Cached rest vertices (n, 3) and faces (m, 3) of body variant ``seed``."""
    # Isotropic remeshing with edge length L gives ~1.12 vertices per L^2 of
    # area; the canonical half body has ~0.84 m^2. Girth variants differ, so
    # the first estimate is corrected once if it misses by more than 3 %.
    s, _ = _shape_factors(seed)
    edge = np.sqrt(1.12 * 0.84 * s * s / (target_vertices / 2.0))
    for _ in range(2):
        hv, hf, cut = _half_body(edge, seed)
        n_full = 2 * len(hv) - int(cut.sum())
        if abs(n_full - target_vertices) <= 0.03 * target_vertices:
            break
        edge *= np.sqrt(n_full / target_vertices)
    v, f = _mirror_halves(hv, hf, cut)
    _check_sphere_topology(v, f)
    v = _relax(v, f, 3, seed)
    v = _project_to_surface(v, True, seed)
    v.setflags(write=False)
    f.setflags(write=False)
    return v, f


# --------------------------------------------------------------------------- #
# Skinning
# --------------------------------------------------------------------------- #

# Skinning capsule radii (m) at the (parent, child) ends of the bone ending at
# each joint; the bone moves with its parent joint.
_BONE_RADII = {
    "spine": (0.14, 0.13), "chest": (0.13, 0.14), "neck": (0.13, 0.05), "head": (0.05, 0.06),
    "head_top": (0.09, 0.07), "hip": (0.12, 0.085), "knee": (0.085, 0.05),
    "ankle": (0.05, 0.033), "toe": (0.04, 0.03), "shoulder": (0.11, 0.05),
    "elbow": (0.05, 0.039), "wrist": (0.039, 0.027), "hand_tip": (0.03, 0.02),
}
_SKIN_FALLOFF = 0.02     # m: weight ~ exp(-(extra distance) / falloff)
_SKIN_SMOOTHING = 16     # Jacobi averaging steps over the mesh edge graph (~6 cm)
_MAX_INFLUENCES = 4


def skinning_weights(vertices: np.ndarray, faces: np.ndarray, joints: np.ndarray,
                     names: tuple[str, ...] = JOINT_NAMES,
                     parents: np.ndarray = _PARENTS) -> np.ndarray:
    """Smooth LBS weights from the distance to the bones.

    Each vertex is influenced by its nearest bone (distance to a tapered
    capsule around it) and the bones sharing a joint with that one, never by
    unrelated bones that happen to be close (the other thigh, say); the
    weights are then averaged over the mesh so they vary smoothly.

    Args:
        vertices: (n, 3) rest positions, metres. faces: (m, 3) int (may be
            empty: then no smoothing).
        joints: (J, 3) rest joint positions; names/parents: the hierarchy.

    Returns:
        (n, J) float64, rows sum to 1, at most 4 non-zeros per row; the
        columns of leaf joints are 0.
    """
    bones = [j for j in range(len(names)) if parents[j] >= 0]
    scale = np.linalg.norm(joints[names.index("head_top")] - joints[names.index("pelvis")]) / 0.79
    dist = np.empty((len(vertices), len(bones)))
    for col, j in enumerate(bones):
        key = names[j].split("_", 1)[1] if names[j].startswith(("left_", "right_")) else names[j]
        ra, rb = (r * scale for r in _BONE_RADII[key])
        dist[:, col] = _sd_capsule(vertices, joints[parents[j]], joints[j], ra, rb)
    # Bones sharing a joint: (parent, child) endpoints intersect.
    ends = [{int(parents[j]), j} for j in bones]
    touching = np.array([[bool(a & b) for b in ends] for a in ends])
    nearest = np.argmin(dist, axis=1)
    extra = dist - dist[np.arange(len(vertices)), nearest][:, None]
    w_bone = np.where(touching[nearest], np.exp(-extra / (_SKIN_FALLOFF * scale)), 0.0)
    owner = np.array([parents[j] for j in bones])
    w = np.zeros((len(vertices), len(names)))
    for col in range(len(bones)):
        w[:, owner[col]] += w_bone[:, col]
    w /= w.sum(axis=1, keepdims=True)
    adj = vertex_adjacency(len(vertices), faces)
    deg = np.asarray(adj.sum(axis=1)).ravel()
    # Neighbour average; an isolated vertex (e.g. of a point cloud) keeps its own weights.
    avg = sp.diags(1.0 / np.maximum(deg, 1.0)) @ adj + sp.diags((deg == 0).astype(float))
    for _ in range(_SKIN_SMOOTHING):
        w = 0.5 * w + 0.5 * (avg @ w)
    # Keep the strongest few influences: sparse, and no faint far-away pulls.
    weakest = np.argsort(w, axis=1)[:, :-_MAX_INFLUENCES]
    np.put_along_axis(w, weakest, 0.0, axis=1)
    w[w < 1e-3] = 0.0
    return w / w.sum(axis=1, keepdims=True)


def _rotation_matrices(pose: dict, names: tuple[str, ...], euler_degrees: bool) -> np.ndarray:
    """(J, 3, 3) local rotations from a pose dict (missing joints: identity)."""
    rots = np.tile(np.eye(3), (len(names), 1, 1))
    for key, value in pose.items():
        if key not in names or key in _LEAVES:
            valid = ", ".join(n for n in names if n not in _LEAVES)
            raise InputError(f"pose: unknown joint {key!r}; valid joints: {valid}")
        a = np.asarray(value, dtype=np.float64)
        if not np.all(np.isfinite(a)):
            raise InputError(f"pose[{key!r}]: rotation is not finite")
        if a.shape == (3, 3):
            if not np.allclose(a @ a.T, np.eye(3), atol=1e-6) or np.linalg.det(a) < 0:
                raise InputError(f"pose[{key!r}]: 3x3 value is not a rotation matrix")
            rots[names.index(key)] = a
        elif a.shape == (3,):
            r = Rotation.from_euler("xyz", a, degrees=True) if euler_degrees else Rotation.from_rotvec(a)
            rots[names.index(key)] = r.as_matrix()
        else:
            raise InputError(f"pose[{key!r}]: need a (3,) rotation vector or a 3x3 matrix, "
                             f"got shape {a.shape}")
    return rots


def _joint_transforms(skeleton: Skeleton, pose: dict, euler_degrees: bool,
                      translation: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """World transforms x -> M[j] x + t[j] of every joint's rigid part; (J,3,3), (J,3)."""
    rots = _rotation_matrices(pose, skeleton.names, euler_degrees)
    c = skeleton.joints
    M = np.empty_like(rots)
    t = np.empty_like(c)
    for j, p in enumerate(skeleton.parents):  # parents precede children
        local_t = c[j] - rots[j] @ c[j]         # rotate about the joint's rest position
        if p < 0:
            M[j], t[j] = rots[j], local_t
        else:
            M[j] = M[p] @ rots[j]
            t[j] = M[p] @ local_t + t[p]
    if translation is not None:
        t = t + np.asarray(translation, dtype=np.float64).reshape(1, 3)
    return M, t


def pose_body(mesh: Mesh, skeleton: Skeleton, pose: dict, *, euler_degrees: bool = False,
              translation: np.ndarray | None = None) -> Mesh:
    """Deform ``mesh`` (a rest body) by linear blend skinning.

    Args:
        mesh: the rest mesh from :func:`rest_body` (or any mesh in the same
            rest frame; weights are then recomputed from its vertices).
        skeleton: the skeleton returned with it.
        pose: joint name -> rotation of that joint: a (3,) rotation vector
            (radians; extrinsic x-y-z Euler angles in degrees if
            ``euler_degrees``) or a
            (3, 3) matrix, in the joint's rest frame (= world axes, x left,
            y up, z forward). Missing joints keep their rest orientation.
            Rotating a joint moves everything below it (the root is
            ``pelvis``: rotating it turns the whole body about the hips).
        translation: optional (3,) global offset, metres.

    Returns:
        A new Mesh with the same faces and vertex order: vertex i of the
        result corresponds to vertex i of ``mesh``.

    Raises:
        InputError: unknown joint or malformed rotation.
    """
    w = skeleton.weights
    if w.shape[0] != mesh.n_vertices:
        w = skinning_weights(mesh.vertices, mesh.faces, skeleton.joints, skeleton.names,
                             skeleton.parents)
    M, t = _joint_transforms(skeleton, pose, euler_degrees, translation)
    used = np.flatnonzero(w.any(axis=0))
    moved = np.einsum("jab,nb->jna", M[used], mesh.vertices) + t[used][:, None, :]
    v = np.einsum("nj,jna->na", w[:, used], moved)
    return Mesh(v, mesh.faces.copy(), name=f"{mesh.name}_posed")


def posed_joints(skeleton: Skeleton, pose: dict, *, euler_degrees: bool = False,
                 translation: np.ndarray | None = None) -> np.ndarray:
    """(J, 3) joint positions (m) after applying ``pose`` (see :func:`pose_body`)."""
    M, t = _joint_transforms(skeleton, pose, euler_degrees, translation)
    # A joint's own rotation fixes its rest position, so its transform places it.
    return np.einsum("jab,jb->ja", M, skeleton.joints) + t


# --------------------------------------------------------------------------- #
# Named poses
# --------------------------------------------------------------------------- #

def _rotvec(axis: np.ndarray, degrees: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    return a / np.linalg.norm(a) * np.radians(degrees)


def _compose(*rotvecs: np.ndarray) -> np.ndarray:
    """Rotation vector of applying ``rotvecs[0]`` first, then the next ones."""
    r = Rotation.identity()
    for rv in rotvecs:
        r = Rotation.from_rotvec(rv) * r
    return r.as_rotvec()


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation (rotation vector) taking direction a onto direction b (no twist)."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-12:
        return np.zeros(3)
    return axis / s * np.arctan2(s, c)


def _arm_ik(side: str, wrist_target: np.ndarray, pole: np.ndarray,
            hand_dir: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Shoulder/elbow(/wrist) rotations putting the wrist at ``wrist_target``.

    Two-bone IK in the plane of shoulder, target and ``pole`` (the elbow
    bends towards the pole); rotations are minimal (twist-free), which is
    what keeps linear blend skinning free of candy-wrapper collapse.
    """
    j = dict(zip(JOINT_NAMES, _REST_JOINTS))
    s = j[f"{side}_shoulder"]
    rest_dir = j[f"{side}_elbow"] - s
    rest_dir /= np.linalg.norm(rest_dir)
    d = wrist_target - s
    dist = min(np.linalg.norm(d), 0.999 * (_UPPER_ARM + _FOREARM))
    u = d / np.linalg.norm(d)
    # Elbow: law of cosines; offset perpendicular to u towards the pole.
    cos_a = (_UPPER_ARM ** 2 + dist ** 2 - _FOREARM ** 2) / (2 * _UPPER_ARM * dist)
    perp = pole - (pole @ u) * u
    perp /= np.linalg.norm(perp)
    a = np.arccos(np.clip(cos_a, -1.0, 1.0))
    elbow = s + _UPPER_ARM * (np.cos(a) * u + np.sin(a) * perp)
    wrist = s + dist * u
    r_sh = Rotation.from_rotvec(_align(rest_dir, elbow - s))
    # The elbow rotation acts in the rest frame, before the shoulder's.
    r_el = Rotation.from_rotvec(_align(rest_dir, r_sh.inv().apply(wrist - elbow)))
    out = {f"{side}_shoulder": r_sh.as_rotvec(), f"{side}_elbow": r_el.as_rotvec()}
    if hand_dir is not None:
        r_arm = r_sh * r_el
        out[f"{side}_wrist"] = _align(rest_dir, r_arm.inv().apply(hand_dir))
    return out


def _mirror_rotvec(rv: np.ndarray) -> np.ndarray:
    """The left/right mirror image (x -> -x) of a rotation vector."""
    return np.asarray(rv) * np.array([1.0, -1.0, -1.0])


def _mirror_pose(pose: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    out = {}
    for k, v in pose.items():
        if k.startswith("left_"):
            k = "right_" + k[5:]
        elif k.startswith("right_"):
            k = "left_" + k[6:]
        out[k] = _mirror_rotvec(v)
    return out


def _symmetric(pose_left: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A left-side pose plus its mirror image on the right."""
    return {**pose_left, **_mirror_pose({k: v for k, v in pose_left.items()
                                         if k.startswith("left_")})}


_X, _Y, _Z = np.eye(3)


@functools.lru_cache(maxsize=1)
def _pose_table() -> dict[str, dict[str, np.ndarray]]:
    """All named poses (rotation vectors); the walk has the left leg forward."""
    flex_left = np.cross(_ARM_DIR, _Z)  # elbow flexion axis (forearm towards +z), left arm
    down = 90.0 - _ARM_DROP_DEG       # shoulder rotation that lets the arm hang vertically
    poses: dict[str, dict[str, np.ndarray]] = {"rest": {}}
    poses["t_pose"] = _symmetric({"left_shoulder": _rotvec(_Z, _ARM_DROP_DEG)})
    poses["walk"] = {
        "left_hip": _rotvec(_X, -25), "left_knee": _rotvec(_X, 10),
        "right_hip": _rotvec(_X, 15), "right_knee": _rotvec(_X, 35), "right_ankle": _rotvec(_X, 12),
        "left_shoulder": _compose(_rotvec(_Z, -down + 18), _rotvec(_X, 14)),
        "right_shoulder": _compose(_rotvec(_Z, down - 18), _rotvec(_X, -18)),
        "left_elbow": _rotvec(flex_left, 15),
        "right_elbow": _mirror_rotvec(_rotvec(flex_left, 25)),
        "spine": _rotvec(_Y, 4), "chest": _rotvec(_Y, 4), "head": _rotvec(_Y, -6),
    }
    # Arms hanging straight down, a little forward: forearms and hands rest
    # against the hips and thighs (a scanner's reconstruction glues them).
    poses["arms_down_touching"] = _symmetric({
        "left_shoulder": _compose(_rotvec(_Z, -down - 1.5), _rotvec(_X, -4)),
        "left_elbow": _rotvec(flex_left, 4),
    })
    # Hands on the hips, elbows out: the palms press on the waist.
    poses["hands_on_hips"] = _symmetric(_arm_ik(
        "left", np.array([0.175, 1.02, 0.0]), pole=np.array([1.0, 0.2, -0.5]),
        hand_dir=np.array([-0.35, -0.45, 0.8])))
    # Sitting on an invisible stool (thighs 72 degrees up) with the hands resting
    # on the thighs.
    sit = _symmetric({"left_hip": _rotvec(_X, -72), "left_knee": _rotvec(_X, 78)})
    sit["spine"] = _rotvec(_X, 6)
    probe = Skeleton(JOINT_NAMES, _PARENTS, _REST_JOINTS, np.zeros((0, len(JOINT_NAMES))))
    pj = dict(zip(JOINT_NAMES, posed_joints(probe, sit)))
    on_thigh = pj["left_hip"] + 0.7 * (pj["left_knee"] - pj["left_hip"]) + np.array([0.02, 0.075, 0])
    # The arms hang from the (leaning) chest: solve their IK in its frame.
    M, t = _joint_transforms(probe, sit, False, None)
    ci = JOINT_NAMES.index("chest")
    arms = _arm_ik("left", M[ci].T @ (on_thigh - t[ci]), pole=M[ci].T @ np.array([0.6, 0.0, -1.0]),
                   hand_dir=M[ci].T @ np.array([-0.1, -0.35, 1.0]))
    sit.update(_symmetric(arms))
    poses["sit"] = sit
    poses["wave"] = {
        "right_shoulder": _rotvec(_Z, -70), "right_elbow": _rotvec(_Z, -60),
        "right_wrist": _rotvec(_Z, 12),
        "left_shoulder": _rotvec(_Z, -down + 25), "head": _rotvec(_Y, -12),
    }
    return poses


POSE_NAMES = ("rest", "t_pose", "walk", "arms_down_touching", "hands_on_hips", "sit", "wave")


def named_pose(name: str) -> dict[str, np.ndarray]:
    """A predefined pose for :func:`pose_body`: joint name -> (3,) rotation vector (rad).

    ``rest`` (A-pose), ``t_pose``, ``walk``, ``arms_down_touching`` (hands
    and forearms against the thighs and hips), ``hands_on_hips`` (palms on
    the waist), ``sit`` (thighs nearly horizontal, hands on the thighs) and
    ``wave`` (right hand raised). The touching poses are the hard cases for
    matching: a scan's reconstruction merges the touching parts.
    """
    table = _pose_table()
    if name not in table:
        raise InputError(f"unknown pose {name!r}; choose one of: {', '.join(POSE_NAMES)}")
    return {k: np.array(v, dtype=np.float64) for k, v in table[name].items()}


# --------------------------------------------------------------------------- #
# Public constructors
# --------------------------------------------------------------------------- #

def rest_body(target_vertices: int = 8000, seed: int = 0) -> tuple[Mesh, Skeleton]:
    """The generated humanoid template in its rest A-pose, and its skeleton.

    Args:
        target_vertices: approximate vertex count (within ~3 %); at least 1000.
        seed: body-shape variant: 0 is the canonical body (1.745 m tall);
            other seeds scale the height by up to +-6 % and the girth of
            torso, head, arms and legs independently by -10 %..+12 %. Each
            variant is meshed independently (no vertex correspondence
            between variants).

    Returns:
        mesh: closed, connected, manifold genus-0 triangle mesh, metres,
            x = left, y = up, z = forward, soles at y = 0. Vertex order:
            the left half (x > 0), the midline (x = 0), then the mirror
            images of the left half in the same order.
        skeleton: joints and LBS weights for :func:`pose_body`.

    Deterministic: the same arguments give the same mesh (results are cached
    per process; each call returns fresh copies).
    """
    if int(target_vertices) != target_vertices or target_vertices < 1000:
        raise InputError(f"target_vertices must be an integer >= 1000, got {target_vertices!r}")
    v, f, w = _build_rigged(int(target_vertices), int(seed))
    s, _ = _shape_factors(int(seed))
    skeleton = Skeleton(JOINT_NAMES, _PARENTS.copy(), _REST_JOINTS * s, w.copy())
    return Mesh(v.copy(), f.copy(), name=f"humanoid_s{seed}"), skeleton


@functools.lru_cache(maxsize=4)
def _build_rigged(target_vertices: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    v, f = _build_body(target_vertices, seed)
    s, _ = _shape_factors(seed)
    w = skinning_weights(v, f, _REST_JOINTS * s)
    w.setflags(write=False)
    return v, f, w


def symmetry_map(mesh: Mesh) -> np.ndarray:
    """Left/right mirror correspondence of a rest-pose body.

    Vertex i maps to the vertex nearest to the mirror image (x -> -x) of
    vertex i. Meaningful for the rest template (symmetric about x = 0), not
    for posed meshes.

    Returns:
        (n,) int64 vertex indices.
    """
    v = mesh.vertices
    _, idx = cKDTree(v).query(v * np.array([-1.0, 1.0, 1.0]))
    return idx.astype(np.int64)


def variant_correspondence(source: Mesh, source_seed: int, target: Mesh, target_seed: int) -> np.ndarray:
    """Vertex correspondence between the rest meshes of two body-shape variants.

    Variants share the skeleton up to the height scale and differ in girth
    per region, so a point of the source body, scaled to the target's height
    and pushed along the target's distance gradient onto the target's
    implicit surface, lands where the same anatomy is (approximately: girth
    changes move points radially from the bone, which this projection
    follows; the error is a small fraction of a limb's radius).

    Args:
        source, target: rest meshes from :func:`rest_body` of ``source_seed``
            and ``target_seed`` (metres).

    Returns:
        (n_source,) int64 index of the target vertex nearest to each
        source vertex's image.
    """
    scale = _shape_factors(int(target_seed))[0] / _shape_factors(int(source_seed))[0]
    image = _project_to_surface(source.vertices * scale, True, int(target_seed))
    _, idx = cKDTree(target.vertices).query(image)
    return idx.astype(np.int64)
