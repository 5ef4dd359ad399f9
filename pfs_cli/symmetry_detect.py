"""Detection of a mesh's rotational symmetries (the method of :mod:`pfs_cli.symmetry`'s module doc)."""

from __future__ import annotations

import math

import numpy as np

from .symmetry import (CONCENTRATION, CONCENTRATION_FLOOR, CONTINUOUS_ANGLES_DEG, DEFAULT_TAIL_TOLERANCE, DEFAULT_TOLERANCE, EIG_TOL, MAX_FOLD, MAX_GROUP,
                       MERGE_AXIS_DEG, MEAN_FLOOR, N_QUERY, N_REFERENCE, Symmetries, fibonacci_sphere)
from .pose import axis_angle_to_rotation


def _axis_angle(axis, angle: float) -> np.ndarray:
    return axis_angle_to_rotation(axis, math.degrees(angle))


def detect_symmetries(mesh, tolerance: float = DEFAULT_TOLERANCE, tail_tolerance: float = DEFAULT_TAIL_TOLERANCE,
                      seed: int = 0, n_query: int = N_QUERY, n_reference: int = N_REFERENCE) -> Symmetries:
    """The rotational symmetries of a loaded :class:`pfs_cli.mesh.Mesh` (or of a bare
    ``trimesh.Trimesh``, whose own frame is then the file's), see the module doc.

    ``tolerance``: how much the mean surface distance after a rotation may exceed the sampling
    noise, as a share of the diameter; ``tail_tolerance``: the same for the mean of the farthest 1%
    of the points (a notch, a handle or a logo breaks a symmetry through it)."""
    import time

    import trimesh

    t0 = time.perf_counter()
    if isinstance(mesh, trimesh.Trimesh):
        tm, R_up, to_orig = mesh, np.eye(3), (lambda p: np.asarray(p, dtype=np.float64))
    else:
        tm, R_up, to_orig = mesh.trimesh, np.asarray(mesh.R_orig2canon, dtype=np.float64), mesh.norm_to_orig
    det = _Detector(tm, tolerance, tail_tolerance, seed, n_query, n_reference)
    rots, kind, cont_axis, spherical = det.run()
    c_orig = np.asarray(to_orig((det.center + det.delta)[None]), dtype=np.float64)[0]

    def orig_rot(R):
        return R_up.T @ R @ R_up

    def orig_T(R):
        Ro = orig_rot(R)
        T = np.eye(4)
        T[:3, :3] = Ro
        T[:3, 3] = c_orig - Ro @ c_orig
        return T

    continuous, discrete = [], []
    if spherical:
        continuous = [{"axis": list(map(float, R_up.T[:, i])), "offset": c_orig.tolist()} for i in range(3)]
    elif cont_axis is not None:
        continuous = [{"axis": (R_up.T @ cont_axis).tolist(), "offset": c_orig.tolist()}]
        discrete = [orig_T(R).reshape(16).tolist() for R in rots]
    else:
        discrete = [orig_T(R).reshape(16).tolist() for R in rots]
    info = {"kind": kind, "seconds": time.perf_counter() - t0, "tests": det.n_tests,
            "eigen_relative": det.eig_rel.tolist(), "diameter_norm": det.diameter}
    return Symmetries(continuous, discrete, info)


def _perpendicular(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    h = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(a, h)
    u /= np.linalg.norm(u)
    return u, np.cross(a, u)


def _surface_moments(tm) -> tuple[np.ndarray, np.ndarray, float]:
    """Area-weighted centroid and covariance of the surface, exact over the triangles."""
    tri = np.asarray(tm.triangles, dtype=np.float64)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    A = float(area.sum())
    s = tri.sum(axis=1)
    mu = (area[:, None] * s).sum(axis=0) / (3 * A)
    sec = np.einsum("f,fvi,fvj->ij", area, tri, tri) + np.einsum("f,fi,fj->ij", area, s, s)
    cov = sec / (12 * A) - np.outer(mu, mu)
    return mu, cov, A


class _Detector:
    def __init__(self, tm, tol, tail_tol, seed, n_query, n_reference):
        import trimesh
        from scipy.spatial import cKDTree

        self.tol, self.tail_tol = tol, tail_tol
        self.n_tests = 0
        self.center, cov, _ = _surface_moments(tm)
        w, V = np.linalg.eigh(cov)
        self.eigval, self.eigvec = w, V
        self.eig_rel = np.abs(np.diff(w)) / max(w[-1], 1e-30)
        pts, fidx = trimesh.sample.sample_surface(tm, n_query + n_query + n_reference, seed=seed)
        pts = np.asarray(pts, dtype=np.float64) - self.center
        self.query = pts[:n_query]
        self.base = pts[n_query:2 * n_query]
        ref = pts[2 * n_query:]
        self.tree = cKDTree(ref)
        normals = np.asarray(tm.face_normals)[np.asarray(fidx)[:n_query]]
        self.normals = normals
        proj = ref @ fibonacci_sphere(200).T  # the diameter: the widest extent over 200 directions (within 1%)
        self.diameter = float(np.ptp(proj, axis=0).max())
        d0, _ = self.tree.query(self.base)
        self.base_mean = float(d0.mean())
        self.base_tail = _tail(d0)
        self.cheap = self.query[:: max(1, n_query // 400)]
        d0c, _ = self.tree.query(self.base[:: max(1, n_query // 400)])
        self.cheap_base = float(d0c.mean())
        self.delta = np.zeros(3)  # the centre the rotations are about, from the surface centroid (an axis re-fit)

    def moved(self, pts, R) -> np.ndarray:
        """``pts`` rotated by ``R`` about the current centre."""
        return (pts - self.delta) @ R.T + self.delta

    # a rotation's excess distances (share of the diameter), both directions
    def excess(self, R) -> tuple[float, float]:
        self.n_tests += 1
        m, t = 0.0, 0.0
        for Rd in (R, R.T):
            d, _ = self.tree.query(self.moved(self.query, Rd))
            m = max(m, (float(d.mean()) - self.base_mean) / self.diameter)
            t = max(t, (_tail(d) - self.base_tail) / self.diameter)
            if m > self.tol or t > self.tail_tol:  # fails one way: no need for the other
                break
        return m, t

    def is_sym(self, R) -> bool:
        m, t = self.excess(R)
        return m <= self.tol and t <= self.tail_tol and not _concentrated(m, t)

    def cheap_score(self, R) -> float:
        self.n_tests += 1
        d, _ = self.tree.query(self.moved(self.cheap, R))
        return (float(d.mean()) - self.cheap_base) / self.diameter

    def refine_axis(self, a, angle: float) -> np.ndarray:
        """The axis near ``a`` (within a few degrees) that best fits a rotation by ``angle``."""
        from scipy.optimize import minimize

        u, v = _perpendicular(a)

        def axis(x):
            b = a + x[0] * u + x[1] * v
            return b / np.linalg.norm(b)

        def score(x):
            self.n_tests += 1
            d, _ = self.tree.query(self.moved(self.query[::4], _axis_angle(axis(x), angle)))
            return float(d.mean())

        r = minimize(score, np.zeros(2), method="Nelder-Mead",
                     options={"initial_simplex": [[0, 0], [0.03, 0], [0, 0.03]], "xatol": 2e-4, "fatol": 1e-6,
                              "maxfev": 80})
        return axis(r.x)

    def axis_order(self, a, only2: bool = False, refine: bool = False) -> tuple[float, list]:
        """(order, generators) of the rotations about axis ``a``: inf for continuous, 1 for none.
        ``refine``: ``a`` is approximate (a normal or a far point); each n-fold is tried about
        the best-fitting axis nearby."""
        if refine:
            for n in range(MAX_FOLD, 1, -1):  # the highest order that fits: it generates the lower ones
                ang = 2 * math.pi / n
                if self.cheap_score(_axis_angle(a, ang)) > 4 * self.tol:
                    continue
                b = self.refine_axis(a, ang)
                if all(self.is_sym(_axis_angle(b, 2 * math.pi * k / n)) for k in range(1, n // 2 + 1)):
                    return float(n), [_axis_angle(b, ang)]
            return 1.0, []
        if only2:
            R = _axis_angle(a, math.pi)
            return (2.0, [R]) if self.is_sym(R) else (1.0, [])
        for n in range(MAX_FOLD, 1, -1):  # the highest order that holds, every power of it checked
            R = _axis_angle(a, 2 * math.pi / n)
            if self.cheap_score(R) > 2 * self.tol:
                continue
            if all(self.is_sym(_axis_angle(a, 2 * math.pi * k / n)) for k in range(1, n // 2 + 1)):
                return float(n), [R]
        return 1.0, []

    def continuous_axis(self, a) -> np.ndarray | None:
        """The axis of a continuous symmetry near ``a`` (through the centroid, else re-fitted), or None.

        The re-fit is tried when the rotations about ``a`` nearly hold: the line (direction within a few
        degrees, through a point within a few percent of the diameter from the centroid) that fits them best
        is tested instead, and kept with its point (:attr:`delta`). A part on one side that moves the
        centroid without changing the shape much (a bottle's label) leaves the centroid off the axis."""
        def holds(b) -> bool:
            return all(self.is_sym(_axis_angle(b, math.radians(g))) for g in CONTINUOUS_ANGLES_DEG)

        if self.cheap_score(_axis_angle(a, math.radians(CONTINUOUS_ANGLES_DEG[0]))) > 2 * self.tol:
            return None
        if holds(a):
            return a
        if self.cheap_score(_axis_angle(a, math.radians(CONTINUOUS_ANGLES_DEG[-1]))) > 3 * self.tol:
            return None  # far from holding at the largest angle: no near-miss to re-fit (an offset of ~1%
            # of the diameter gives about 2 x tol there)
        b, delta = self.fit_axis_line(a)
        old, self.delta = self.delta, delta
        if holds(b):
            return b
        self.delta = old
        return None

    def fit_axis_line(self, a) -> tuple[np.ndarray, np.ndarray]:
        """The line near the axis ``a`` through the centroid about which rotations by two unrelated angles
        fit best: (direction, its point's offset from the centroid), bounded to 3 degrees and 3% of the
        diameter."""
        from scipy.optimize import minimize

        u, v = _perpendicular(a)
        q = self.cheap
        tilt_max, off_max = math.tan(math.radians(3.0)), 0.03 * self.diameter

        def line(x):
            b = a + x[0] * u + x[1] * v
            return b / np.linalg.norm(b), x[2] * u + x[3] * v

        def score(x):
            self.n_tests += 1
            b, c = line(x)
            penalty = max(0.0, math.hypot(x[0], x[1]) - tilt_max) + max(0.0, math.hypot(x[2], x[3]) - off_max)
            total = 0.0
            for g in (CONTINUOUS_ANGLES_DEG[2], 180.0):
                d, _ = self.tree.query((q - c) @ _axis_angle(b, math.radians(g)).T + c)
                total += float(d.mean())
            return total + 10.0 * penalty

        step = 0.01 * self.diameter
        r = minimize(score, np.zeros(4), method="Nelder-Mead",
                     options={"initial_simplex": np.vstack([np.zeros(4), np.diag([0.02, 0.02, step, step])]),
                              "xatol": 1e-5, "fatol": 1e-7, "maxfev": 150})
        return line(r.x)

    def flips(self, a, order: float) -> list[np.ndarray]:
        """Half-turns about axes perpendicular to ``a`` (a scan of the angle in the plane, refined)."""
        from scipy.optimize import minimize_scalar

        u, v = _perpendicular(a)

        def flip(th):
            return _axis_angle(math.cos(th) * u + math.sin(th) * v, math.pi)

        if math.isinf(order):
            R = flip(0.0)
            return [R] if self.is_sym(R) else []
        span = math.pi / max(1, int(order))
        n = max(12, int(math.ceil(math.degrees(span) / 2.0)))
        ths = np.arange(n) * span / n
        sc = np.array([self.cheap_score(flip(t)) for t in ths])
        out = []
        for i in np.argsort(sc)[:3]:
            if sc[i] > 4 * self.tol:
                break
            lo, hi = ths[i] - span / n, ths[i] + span / n
            r = minimize_scalar(lambda t: self.cheap_score(flip(t)), bounds=(lo, hi), method="bounded",
                                options={"xatol": 1e-4})
            R = flip(float(r.x))
            if self.is_sym(R):
                out.append(R)
                break
        return out

    def extra_axes(self) -> list[np.ndarray]:
        """Candidate axes when the covariance is isotropic: dominant normals, farthest points."""
        cands = []
        nrm = self.normals[:: max(1, len(self.normals) // 1500)]
        dots = np.abs(nrm @ nrm.T)
        support = (dots > math.cos(math.radians(3))).sum(axis=1).astype(float)
        cands += _modes(nrm, support, 6)
        q = self.query
        r = np.linalg.norm(q, axis=1)
        top = np.argsort(-r)[:200]
        dirs = q[top] / r[top, None]
        cands += _modes(dirs, r[top], 6)
        return cands

    def run(self):
        V, rel = self.eigvec, self.eig_rel
        iso = rel[0] < EIG_TOL and rel[1] < EIG_TOL
        gens: list[np.ndarray] = []
        if not iso and rel[0] >= EIG_TOL and rel[1] >= EIG_TOL:  # three distinct axes: half-turns only
            for i in range(3):
                gens += self.axis_order(V[:, i], only2=True)[1]
            return self._group(gens)
        # the exact candidates: the single eigenvalue's axis, or (isotropic) the three eigenvectors
        axes = [V[:, i] for i in range(3)] if iso else [V[:, 2 if rel[0] < EIG_TOL else 0]]
        orders = []
        for a in axes:
            b = self.continuous_axis(a)
            if b is not None:
                if iso and self._continuous_perp(b):
                    return [], "spherical", None, True
                fl = self.flips(b, math.inf)
                return fl, ("continuous+flip" if fl else "continuous"), b, False
            o, g = self.axis_order(a)
            orders.append(o)
            gens += g
        if iso:  # a cube, a tetrahedron...: axes among the dominant normals and the farthest points
            known = [_rot_axis(R) for R in self._build(gens, check=False)[1:]]
            for a in self.extra_axes():
                if any(abs(float(a @ k)) > math.cos(math.radians(4)) for k in known):
                    continue  # an axis of the group found so far
                o, g = self.axis_order(a, refine=True)
                if o > 1:
                    axes.append(_rot_axis(g[0]))
                    orders.append(o)
                    gens += g
                    known = [_rot_axis(R) for R in self._build(gens, check=False)[1:]]
        main = int(np.argmax(orders))
        if orders[main] > 1 or not iso:
            gens += self.flips(axes[main], orders[main])
        return self._group(gens)

    def _group(self, gens):
        group = self._build(gens, check=True)
        return group[1:], _group_kind(group[1:]), None, False

    def _build(self, gens, check: bool) -> list[np.ndarray]:
        """The group of ``gens`` (identity first), built one generator at a time, best first: the
        generators are ordered by rotation order (highest first), then by fit; one whose axis lies
        within :data:`MERGE_AXIS_DEG` of a kept generator's is dropped (two estimates of one axis, which
        would generate small spurious rotations), and so is one whose group overflows or (``check``)
        gives a member that is no symmetry. What is kept is always a closed group."""
        scored = []
        for G in gens:
            G = _orthonormal(G)
            order = _rotation_order(G)
            fit = self.excess(G)[0] if check else 0.0
            scored.append((-order, fit, G))
        scored.sort(key=lambda x: (x[0], x[1]))
        kept_axes: list[np.ndarray] = []
        kept: list[np.ndarray] = []
        group = [np.eye(3)]
        for _, _, G in scored:
            a = _rot_axis(G)
            if any(abs(float(a @ k)) > math.cos(math.radians(MERGE_AXIS_DEG)) for k in kept_axes):
                continue
            trial = _closure(kept + [G])
            if len(trial) > MAX_GROUP:
                continue
            if check:
                new = [R for R in trial[1:] if not _contains(group, R)]
                if not all(self.is_sym(R) for R in new):
                    continue
            kept.append(G)
            kept_axes.append(a)
            group = trial
        return group

    def _continuous_perp(self, a) -> bool:
        u, _ = _perpendicular(a)
        return all(self.is_sym(_axis_angle(u, math.radians(g))) for g in CONTINUOUS_ANGLES_DEG[:3])


def _concentrated(mean: float, tail: float) -> bool:
    """A deviation held by a few points: a tail above :data:`CONCENTRATION_FLOOR` and more than
    :data:`CONCENTRATION` times the mean (the mean counted as at least :data:`MEAN_FLOOR`)."""
    return tail > CONCENTRATION_FLOOR and tail > CONCENTRATION * max(mean, MEAN_FLOOR)


def _tail(d: np.ndarray) -> float:
    k = max(1, len(d) // 100)
    return float(np.partition(d, len(d) - k)[-k:].mean())


def _modes(dirs: np.ndarray, weight: np.ndarray, k: int) -> list[np.ndarray]:
    """Up to ``k`` distinct axis directions of highest weight (non-maximum suppression, 10 degrees)."""
    out = []
    for i in np.argsort(-weight):
        d = dirs[i]
        if all(abs(float(d @ o)) < math.cos(math.radians(10)) for o in out):
            out.append(d / np.linalg.norm(d))
            if len(out) >= k:
                break
    return out


def _dedupe_axes(axes) -> list[np.ndarray]:
    out = []
    for a in axes:
        a = np.asarray(a, dtype=np.float64)
        a = a / np.linalg.norm(a)
        if all(abs(float(a @ o)) < math.cos(math.radians(2)) for o in out):
            out.append(a)
    return out


def _rotation_order(R: np.ndarray) -> int:
    """The smallest n <= :data:`MAX_FOLD` with R^n = identity, from R's angle (0 when none)."""
    ang = math.acos(max(-1.0, min(1.0, (float(np.trace(R)) - 1) / 2)))
    for n in range(1, MAX_FOLD + 1):
        k = round(ang * n / (2 * math.pi))
        if abs(ang * n - 2 * math.pi * k) < 0.02 * n:
            return n
    return 0


def _contains(group: list[np.ndarray], R: np.ndarray) -> bool:
    return any(float(np.abs(G - R).max()) < 0.02 for G in group)


def _orthonormal(R: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(R)
    return U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt


def _closure(gens: list[np.ndarray]) -> list[np.ndarray]:
    """The group generated by ``gens`` (identity first), members equal within ~1 degree merged;
    stops past :data:`MAX_GROUP` members (inexact generators)."""
    group = [np.eye(3)]
    stack = np.eye(3)[None]

    def add(R) -> bool:
        nonlocal stack
        if (np.abs(stack - R).max(axis=(1, 2)) < 0.02).any():
            return False
        R = _orthonormal(R)
        group.append(R)
        stack = np.concatenate([stack, R[None]])
        return True

    frontier = [g for g in gens if add(g)]
    while frontier and len(group) <= MAX_GROUP:
        new = []
        for A in frontier:
            for B in list(group[1:]):
                for C in (A @ B, B @ A):
                    if len(group) > MAX_GROUP:
                        return group
                    if add(C):
                        new.append(group[-1])
        frontier = new
    return group


def _group_kind(members: list[np.ndarray]) -> str:
    """A name for a finite rotation group given its members other than the identity."""
    n = len(members) + 1
    if n == 1:
        return "none"
    angles = [math.acos(max(-1.0, min(1.0, (float(np.trace(R)) - 1) / 2))) for R in members]
    axes = _dedupe_axes([_rot_axis(R) for R in members])
    if len(axes) == 1:
        return f"C{n}"
    half_turns = sum(abs(a - math.pi) < 0.02 for a in angles)
    if n == 12 and half_turns == 3 and len(axes) == 7:
        return "T12"
    if n == 24 and half_turns == 9 and len(axes) == 13:
        return "O24"
    if n == 60 and half_turns == 15:
        return "I60"
    if n % 2 == 0 and half_turns >= n // 2:
        return f"D{n // 2}"
    return f"discrete{n}"


def _rot_axis(R: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eig(R)
    return np.real(V[:, int(np.argmin(np.abs(w - 1)))])
