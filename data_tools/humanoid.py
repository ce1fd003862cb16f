"""A generated, rigged humanoid body: template and ground-truth poses without downloaded data.

The body is an implicit surface: a smooth union of tapered capsules and
ellipsoids laid around a skeleton (metres, about 1.75 m tall, A-pose).
Axes follow SMPL/FAUST: **x = the subject's left, y = up, z = forward**
(the subject faces +z), soles at y = 0.

Meshing: marching tetrahedra (Freudenthal/Kuhn split of a regular grid,
so the output is manifold by construction) of the right-hand half x >= 0,
isotropic remeshing of that half with pymeshlab, then mirroring it. The
template therefore has *exactly* mirror-symmetric connectivity, which makes
:func:`symmetry_map` an exact involution on the symmetric part; a small
deliberate asymmetry (a slightly thicker right, i.e. dominant, arm) is added
afterwards by projecting the vertices onto the final implicit surface, so
the body is approximately, not exactly, bilaterally symmetric, like a person.

Posing: linear blend skinning (LBS) with smooth weights derived from the
distance to the bones. A posed mesh keeps the rest mesh's vertex count and
order, so vertex i of any pose corresponds to vertex i of the rest template.
Pose rotations are rotation vectors (radians) expressed in the *rest* frame
of the joint; every rest joint frame is aligned with the world axes.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from scanmatch.errors import InputError
from scanmatch.mesh import Mesh, vertex_adjacency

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
        _ellipsoid(wrist + 0.085 * d, [0.085, 0.045, 0.017], 0.02, "arms", axes=hand_axes),  # hand
        _capsule(wrist + 0.035 * d + np.array([0, 0, 0.03]),
                 wrist + 0.09 * d + np.array([0, 0, 0.06]) - 0.012 * palm_normal,
                 0.013, 0.011, 0.012, "arms"),  # thumb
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
    d = np.full(len(p), _FAR)
    for pr in _body_prims(asymmetric, seed):
        # Beyond its fillet a primitive leaves the smooth union unchanged near
        # the surface, so it is evaluated only inside its padded box.
        margin = pr.blend + _BAND
        sel = np.all((p >= pr.lo - margin) & (p <= pr.hi + margin), axis=1)
        idx = np.flatnonzero(sel)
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
