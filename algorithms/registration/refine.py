# Thesis Algorithm 5: joint registration of the preop model (D), the LUS probe pose (xi, theta)
# and the US extrinsic e to one laparoscopic image and one ultrasound image. cam frame, metres;
# reported costs in mm / px / rad / counts as the terms define them.
"""Algorithm 5: initialisation (lines 1-4) and the refinement loop (lines 5-11)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.optimize import differential_evolution, minimize, minimize_scalar

from algorithms.registration import terms
from algorithms.registration.base import (
    BaseOptions,
    BaseResult,
    ImageAnnotations,
    c2_blocks,
    reg_prp_to_lap,
)
from algorithms.registration.blas import single_threaded_blas
from algorithms.registration.geometry import (
    SurfaceIndex,
    enclosed_volume,
    head_pose,
    probe_samples,
    query_surface,
    rigid_fit,
    transducer_samples,
    xi_from_axis,
)
from algorithms.registration.model import DeformableModel, Pose
from algorithms.registration.solver import (
    Block,
    ResidualFn,
    SolveHistory,
    levenberg_marquardt,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class ProbeModel:
    """LUS probe geometry (metres): head radius, articulation-to-tip length, transducer
    length, and the distance behind the tip centre of US column 0 at e = 0."""

    radius: float = 0.005
    head_length: float = 0.030
    transducer_length: float = 0.028
    us_start: float = 0.001


@dataclass(frozen=True)
class UltrasoundObservation:
    """One US image's tumour annotation, its vessel walls and coupled columns.

    Attributes:
        profile_px: (P, 2) tumour contour (u, v) px; empty when no tumour is seen.
        scale: (2,) (s_x, s_y) m/px. T_head_us0: (4, 4) us -> head at e = 0.
        image_size: (n_u, n_v) px of the US image, or None (field of view unbounded). With
            it, C7 and C8 compare only the part of the tumour inside the image: the profile
            without its points on the image border, the section clipped to the field of view.
        vessel_walls_px: the walls of the vessel sections the image shows (not in the
            thesis; C10): per section, (i, (K, 2) (u, v) px points in order along its
            outline, without the parts that are not the vessel's wall), i the vessel's index
            in the model (`PreopModel.vessel_of_face`): a surgeon names the vessels a LUS
            image shows (the portal branches, the hepatic veins, the vena cava).
        coupled_columns: (n_u,) bool the image columns whose transducer element is coupled
            (the rest image nothing), or None (all; needs image_size).
    """

    profile_px: FloatArray
    scale: FloatArray
    T_head_us0: FloatArray
    image_size: tuple[int, int] | None = None
    vessel_walls_px: tuple[tuple[int, FloatArray], ...] = ()
    coupled_columns: NDArray[np.bool_] | None = None

    def __post_init__(self) -> None:
        c = self.coupled_columns
        if c is not None and (self.image_size is None or np.shape(c) != (self.image_size[0],)):
            raise ValueError("coupled_columns needs image_size and one entry per image column, "
                             f"got shape {np.shape(c)}")

    @property
    def fov(self) -> terms.FieldOfView | None:
        """The image's field of view, m (pixel centres end to end), with its coupled columns."""
        if self.image_size is None:
            return None
        w, d = (np.asarray(self.image_size, dtype=np.float64) - 1.0) * np.asarray(self.scale)
        cols = None if self.coupled_columns is None else np.asarray(self.coupled_columns, bool)
        return terms.FieldOfView(float(w), float(d), cols)


@dataclass(frozen=True)
class RefineOptions:
    """Weights (thesis 5.4: lambda2 0.1, lambda3 = lambda4 = lambda5 = 10, lambda8 3, tau 3.5)
    and solver settings of Algorithm 5.

    Attributes:
        tau_mm: convergence when the Frobenius norm of the change of the control-node
            displacements is below it, mm.
        max_rounds: refinement rounds at most. gn_iterations: LM iterations per round.
        de_maxiter, de_popsize, seed: differential evolution (scipy) settings.
        xi_bounds: half-widths of the DE box about the current xi: angles (rad), position (m).
        theta_bound: half-width about the current theta, rad. e_bounds: (lo, hi) m, narrowed
            to the shifts that keep the image's aperture on the head (`e_range`).
        mismatch_mm: C7 above it after refinement flags the tumour profile as unmatched.
        mismatch_size, mismatch_min_extent: so does a depth extent of the US profile that
            differs from the registered section's by more than this factor (0.2: +-20 %,
            the size change thesis 5.4.3 (iv) calls significant), tested when the profile
            spans at least mismatch_min_extent (m) in depth and in width (a sliver of a
            tumour the lateral border cuts is not sized). C7 is centred and compares only
            what the image shows, so a grown tumour cut by the image border passes C7.
        mismatch_volume: so does a registered tumour whose volume differs from the preop
            model's by more than this fraction: to fit the profile (C9) the deformation had
            to inflate or shrink it, which the near-incompressible liver (nu = 0.45) does
            not do (at most 3 % on the study's cases without evolution; docs). Tested only
            on a profile that is sized (mismatch_min_extent): fitted to a sliver, C9 and
            C10 may squeeze the tumour by more (p0_strong: 0.94-0.97; docs).
        mismatch_grown: so does a US profile deeper, by more than this fraction, than every
            cut of the preop tumour parallel to the registered plane: the tumour grew
            (p0_evolution, 1.4x: 1.20-1.21; at most 0.94 on the other cases; docs).
        lup_tilts_deg, lup_tilt_step_deg, lup_c3_tol_px: the LUP branch choice (line 2.5,
            see `_lup_branch`): head tilts searched (+-, step), and how close to the best C3 a
            branch's C3 must be to compete on contact; lup_tilts_deg = 0 keeps the LUP pose.
        max_c3_px: a LUP pose whose C3 (mean px) is above it does not fit the probe
            contour: the probe terms are not used, the base result is returned with the
            flag 'probe_unreliable'.
        contact_gap: the probe-liver distance at contact, m (the twin's 0.5 mm contact margin):
            the branch choice aims at it and C5's gap counts only beyond it.
        indent_tol: how deep the probe may press into the model's surface, m: C4's solver
            residual is the penetration beyond it. A LUS probe is pressed onto the liver to
            couple; the 200-node model cannot make that local dent, and pushing its surface
            out of the probe moves the tissue around it, tumour included (docs).
        max_penetration: a probe (after line 2.5) deeper than this in the base model ends the
            registration with the base result, flag 'probe_unreliable', m.
        de_prior_sigma: (axis angles rad, tip m, theta rad, e m): the DE adds
            sum((x - x_init) / sigma)^2 to its objective (a Gaussian prior about the pose
            of lines 2-4; None: no prior). On e, the calibration's uncertainty (2 mm).
        de_lambda7, de_lambda8, de_lambda9: weights of C7, C8 and C9 (mm) beside lambda3 C3
            in the DE's objective (line 7). The thesis' is C7 + lambda3 C3 (1, 0, 0). The
            default is C9 alone: C7 and C8 compare the profile with the plane's section of
            the model tumour and cost 50 mm when the plane misses it, so they force the
            plane onto the model tumour even where the true plane misses it (a profile that
            grazes the tumour; docs); C9, the profile's distance to the model tumour in 3D,
            is continuous there and sees the offsets along the head axis (e) and across the
            plane.
        gn_free: what the Gauss-Newton steps (lines 3, 9) move: "all" (rigid placement and
            deformation, as the thesis) or "deform" (the base method's placement is kept).
        lambda9: weight of C9 (not in the thesis: the US profile points to the model tumour's
            surface, mean mm^2 over the profile's points) in line 9, as lambda8; 0 leaves it
            out (the thesis' line 9).
        lambda10, de_lambda10: weights of C10 (not in the thesis: the US vessel walls' points
            to the surface of the model vessel each belongs to, as C9 for the tumour) in
            line 9 and in the DE. C10 is used only where the image shows a wall of one of the
            model's vessels; 0 leaves it out.
        vessel_gate_mm: a vessel whose wall points lie farther than this (mean, mm) from the
            model vessel after line 4 is left out of C10 (flag 'vessel_far'): the model has
            it elsewhere than the image (a vessel the base method misplaced, as the vena cava
            behind the liver, or a misnamed one), farther than the refinement can bring it.
        mirror_min_mm: after round 1's line 9, a model tumour whose centroid lies more than
            this (mm) off the US plane is also tried mirrored across it, and the lower line-9
            cost kept (not in the thesis; `_other_side`, flag 'mirrored'); None: not tried.
        mirror_iterations: LM iterations of each of the two branches. The mirrored start
            moves the tissue about the tumour too (vessels included) and needs more than
            gn_iterations to settle (p1_pneumo with traced outlines: C10 0.66 after 8).
    """

    lambda2: float = 0.1
    lambda3: float = 10.0
    lambda4: float = 10.0
    lambda5: float = 10.0
    lambda8: float = 3.0
    tau_mm: float = 3.5
    max_rounds: int = 4
    gn_iterations: int = 8
    de_maxiter: int = 25
    de_popsize: int = 8
    seed: int = 0
    xi_bounds: tuple[float, float] = (np.radians(3.0), 0.003)
    theta_bound: float = np.radians(60.0)
    e_bounds: tuple[float, float] = (-0.005, 0.005)
    mismatch_mm: float = 1.5
    gn_free: str = "all"
    lup_tilts_deg: float = 24.0
    lup_tilt_step_deg: float = 2.0
    lup_c3_tol_px: float = 0.05
    contact_gap: float = 0.0005
    max_c3_px: float = 2.0
    indent_tol: float = 0.005
    mismatch_size: float = 0.2
    mismatch_min_extent: float = 0.005
    mismatch_volume: float = 0.05
    mismatch_grown: float = 0.1
    converge_c8_mm: float | None = 1.0
    max_penetration: float = 0.010
    de_prior_sigma: tuple[float, float, float, float] | None = (np.radians(1.0), 0.0005,
                                                                np.radians(2.5), 0.002)
    de_lambda7: float = 0.0
    de_lambda8: float = 0.0
    de_lambda9: float = 4.0
    lambda9: float = 3.0
    lambda10: float = 1.0
    de_lambda10: float = 1.0
    vessel_gate_mm: float = 20.0
    mirror_min_mm: float | None = 1.0
    mirror_iterations: int = 16
    base: BaseOptions = field(default_factory=BaseOptions)


@dataclass
class RefineResult:
    """Outcome of Algorithm 5.

    Attributes:
        ok: a registration was made (False: the base method failed; see reason).
        reason: '' or why not. flags: conditions met, e.g. 'no_us_tumour',
            'tumour_mismatch' (the preop tumour does not match the US profile: thesis 5.4.4,
            AR should not be shown), 'not_converged', 'probe_unreliable' (the probe pose
            does not fit the probe contour: the base result is returned), 'vessel_far' (a
            vessel the US shows was left out of C10, `RefineOptions.vessel_gate_mm`),
            'mirrored' (round 1 kept the tumour mirrored across the US plane,
            `RefineOptions.mirror_min_mm`).
        pose: D. xi: (5,). theta: rad. e: m.
        tumour_cam: (M, 3) the deformed tumour (for full-tumour AR).
        rounds: per refinement round, the cost of each term (C1-C8, and C9, C10).
        base_pose: D after line 1. init_xi: xi after line 2. seconds: wall time.
        depth_ratio: depth extent of the US profile over that of the registered tumour's
            section (both within the field of view) after refinement; None when not
            measured (no tumour, or a profile under `RefineOptions.mismatch_min_extent`).
        volume_ratio: the registered tumour's volume over the preop model's.
        section_ratio: depth extent of the US profile over that of the deepest cut of the
            preop tumour parallel to the registered plane (`_Problem.section_ratio`); None
            when not measured (no tumour, or no cut inside the field of view).
    """

    ok: bool
    reason: str
    flags: list[str]
    pose: Pose
    xi: FloatArray
    theta: float
    e: float
    tumour_cam: FloatArray
    rounds: list[dict[str, float]] = field(default_factory=list)
    base_pose: Pose | None = None
    init_xi: FloatArray | None = None
    seconds: float = 0.0
    history: SolveHistory | None = None
    depth_ratio: float | None = None
    volume_ratio: float = 1.0
    section_ratio: float | None = None

    @property
    def show_ar(self) -> bool:
        """Whether the full-tumour AR may be shown (thesis 5.4.4)."""
        return self.ok and "tumour_mismatch" not in self.flags


class _Problem:
    """The fixed data of one registration and the thesis cost terms on it."""

    def __init__(self, model: DeformableModel, ann: ImageAnnotations, K: FloatArray,
                 probe_contour: FloatArray, us: UltrasoundObservation, probe: ProbeModel,
                 o: RefineOptions) -> None:
        self.model, self.ann, self.K, self.o, self.probe = model, ann, K, o, probe
        c = np.asarray(probe_contour, dtype=np.float64).reshape(-1, 2)
        # C3 is evaluated thousands of times by DE: an even subset of the contour suffices
        # for its mean (documented in docs/registration.md).
        self.contour = c[np.linspace(0, len(c) - 1, min(len(c), 80)).astype(int)] if len(c) else c
        self.us = us
        self.samples = probe_samples(probe.radius, probe.head_length, 520)
        self.trans = transducer_samples(probe.radius, probe.us_start, probe.transducer_length, 32)
        prof = terms.profile_metric(us.profile_px, us.scale)
        self.fov = us.fov
        self.profile = (terms.profile_in_fov(terms.resample_closed(prof, 1e-3), self.fov)
                        if len(prof) >= 3 else np.zeros((0, 2)))
        self.has_tumour = len(self.profile) >= 3
        self.faces = model.preop.liver_faces
        self.tfaces = model.preop.tumour_faces
        # C10's points: each vessel wall every 1 mm, off the image border, grouped by vessel
        # (the vessel's index, its model faces, the points).
        pre = model.preop
        self.walls: list[tuple[int, IntArray, FloatArray]] = []
        for i in sorted({i for i, _ in us.vessel_walls_px}):
            faces = pre.vessel_faces[pre.vessel_of_face == i]
            pts = [terms.profile_in_fov(terms.thin_polyline(terms.profile_metric(w, us.scale),
                                                            1e-3), self.fov)
                   for j, w in us.vessel_walls_px if j == i]
            if len(faces) and sum(map(len, pts)):
                self.walls.append((i, faces, np.vstack(pts)))

    @property
    def n_wall(self) -> int:
        return sum(len(p) for *_, p in self.walls)

    @property
    def has_vessels(self) -> bool:
        return self.n_wall >= 3

    def drop_far_vessels(self, pose: Pose, xi: FloatArray, theta: float, e: float,
                         gate_mm: float) -> list[int]:
        """Leave out of C10 the vessels whose wall points lie farther than `gate_mm` (mean)
        from their model vessel at this start; returns their indices."""
        d = self.wall_distances(self.vessel_surfaces(pose), xi, theta, e)
        far = [i for (i, *_), di in zip(self.walls, d, strict=True) if 1e3 * di > gate_mm]
        self.walls = [w for w in self.walls if w[0] not in far]
        return far

    # ---- thesis values
    def c3_mean_px(self, xi: FloatArray) -> float:
        n = max(len(self.contour), 1)
        return terms.c3_probe_reprojection(xi, self.contour, self.K, self.probe.radius,
                                           self.probe.head_length) / n

    def c78_mm(self, tumour: FloatArray, xi: FloatArray, theta: float, e: float
               ) -> tuple[float, float]:
        """(C7, C8) in mm for one pose of the US plane."""
        T = terms.T_cam_us(xi, theta, e, self.us.T_head_us0)
        sl = terms.slice_tumour(tumour, self.tfaces, T, fov=self.fov)
        return (1e3 * terms.c7_profile_shape(self.profile, sl),
                1e3 * terms.c8_profile_position(self.profile, sl))

    def c9_mm(self, tumour: SurfaceIndex, xi: FloatArray, theta: float, e: float) -> float:
        """C9 in mm for one pose of the US plane (`tumour`: the model tumour's surface)."""
        return 1e3 * terms.c9_profile_surface(self.profile_cam(xi, theta, e), tumour)

    def vessel_surfaces(self, pose: Pose) -> list[SurfaceIndex]:
        """The surface of each model vessel that C10's walls name, at D."""
        V = self.model.vessels(pose)
        return [SurfaceIndex(V, faces) for _, faces, _ in self.walls]

    def wall_distances(self, vessels: list[SurfaceIndex], xi: FloatArray, theta: float,
                       e: float) -> list[float]:
        """Per vessel of C10, C9's distance (mean, m) of its wall points, placed by this pose
        of the US plane, to its model vessel (`vessels`: `vessel_surfaces`)."""
        T = terms.T_cam_us(xi, theta, e, self.us.T_head_us0)
        return [terms.c9_profile_surface(terms.us_points_cam(p, T), s)
                for (*_, p), s in zip(self.walls, vessels, strict=True)]

    def c10_mm(self, vessels: list[SurfaceIndex], xi: FloatArray, theta: float, e: float
               ) -> float:
        """C10 in mm for one pose of the US plane: `wall_distances` over all the points."""
        d = self.wall_distances(vessels, xi, theta, e)
        total = sum(len(p) * di for (*_, p), di in zip(self.walls, d, strict=True))
        return 1e3 * total / self.n_wall

    def depth_ratio(self, tumour: FloatArray, xi: FloatArray, theta: float, e: float
                    ) -> float | None:
        """Depth extent (along v, which the image's lateral borders do not cut) of the US
        profile over that of the model tumour's section; None if either is too small."""
        T = terms.T_cam_us(xi, theta, e, self.us.T_head_us0)
        sl = terms.slice_tumour(tumour, self.tfaces, T, fov=self.fov)
        if len(sl.points) < 2 or not self.sized:
            return None
        ds = float(np.ptp(sl.points[:, 1]))
        return float(np.ptp(self.profile[:, 1])) / ds if ds > 0 else None

    @property
    def sized(self) -> bool:
        """Whether the profile spans o.mismatch_min_extent in depth and in width: a profile
        the image shows only a sliver of (a grazing plane, a tumour the lateral border or the
        uncoupled columns cut) does not tell the tumour's size."""
        extent = np.ptp(self.profile, axis=0) if self.has_tumour else np.zeros(2)
        return float(extent.min()) >= self.o.mismatch_min_extent

    def section_ratio(self, tumour: FloatArray, xi: FloatArray, theta: float, e: float,
                      step: float = 5e-4) -> float | None:
        """Depth extent of the US profile over that of the deepest section of the preop
        tumour (its shape, placed on the registered `tumour` by a rigid fit) by the planes
        parallel to the US plane, `step` apart, inside the field of view; None when none cuts
        it there. Above 1, no cut of the preop tumour in this orientation is as deep as the
        image's: the tumour grew, however the registration deformed it."""
        pre = self.model.preop.tumour_vertices
        R, t = rigid_fit(pre, tumour)
        X = pre @ R.T + t
        T = terms.T_cam_us(xi, theta, e, self.us.T_head_us0)
        z = (X - T[:3, 3]) @ T[:3, 2]
        deepest = 0.0
        for dz in np.arange(z.min() + step / 2, z.max(), step):
            Tz = T.copy()
            Tz[:3, 3] += dz * T[:3, 2]
            sl = terms.slice_tumour(X, self.tfaces, Tz, spacing=step, fov=self.fov)
            if len(sl.points) >= 2:
                deepest = max(deepest, float(np.ptp(sl.points[:, 1])))
        return float(np.ptp(self.profile[:, 1])) / deepest if deepest > 0 else None

    def costs(self, pose: Pose, xi: FloatArray, theta: float, e: float) -> dict[str, float]:
        m = self.model
        V = m.surface(pose)
        P = terms.probe_points_cam(xi, theta, self.samples)
        fn, n = c2_blocks(m, self.ann, self.K, 1.0)
        c2 = sum(float(b.r @ b.r) for b in fn(pose, False)) / max(n, 1)
        out = {"C1": m.c1(pose), "C2": c2, "C3": self.c3_mean_px(xi),
               "C4": terms.c4_non_collision(P, V, self.faces),
               "C5": 1e3 * terms.c5_contact_position(P, V, self.faces) / len(P),
               "C6": terms.c6_transducer_orientation(xi, theta, self.trans, V, self.faces)}
        if self.has_tumour:
            tum = m.tumour(pose)
            out["C7"], out["C8"] = self.c78_mm(tum, xi, theta, e)
            out["C9"] = self.c9_mm(SurfaceIndex(tum, self.tfaces), xi, theta, e)
        if self.has_vessels:
            out["C10"] = self.c10_mm(self.vessel_surfaces(pose), xi, theta, e)
        return out

    # ---- Gauss-Newton blocks (line 3 and line 9)
    def contact_blocks(self, xi: FloatArray, theta: float, e: float, with_tumour: bool):
        """Residual function of C4, C5 (and C8) for the LM over D, in mm."""
        m, o = self.model, self.o
        pre = m.preop
        P = terms.probe_points_cam(xi, theta, self.samples)
        n = len(P)

        def fn(pose: Pose, jac: bool = True) -> list[Block]:
            V = m.surface(pose)
            q = query_surface(P, V, self.faces)
            # C4 in its least-squares form: the penetration beyond the indentation the
            # probe may make (see RefineOptions.indent_tol).
            inside = q.signed < -o.indent_tol
            r4 = np.where(inside, -q.signed - o.indent_tol, 0.0)
            # C5 in its least-squares form: the gap between the probe and the liver (the
            # nearest sample's outside distance) beyond the contact margin, zero in contact
            # (see docs/registration.md).
            k = int(np.argmin(q.signed))
            gap = max(float(q.signed[k]) - o.contact_gap, 0.0)
            r5 = np.array([gap])
            out = [Block("C4", o.lambda4 / n * 1e6, r4, None), Block("C5", o.lambda5 * 1e6, r5,
                                                                     None)]
            if jac:
                Jd = terms.surface_jacobian(q, self.faces, len(V))
                J4 = sp.diags(np.where(inside, -1.0, 0.0)) @ Jd
                J5 = Jd[k] if gap > 0 else Jd[k] * 0.0
                out[0] = Block("C4", out[0].lam, r4,
                               m.chain(J4, pre.liver_vertices, m.W3_surface, pose))
                out[1] = Block("C5", out[1].lam, r5,
                               m.chain(J5, pre.liver_vertices, m.W3_surface, pose))
            if with_tumour and self.has_tumour:
                T = terms.T_cam_us(xi, theta, e, self.us.T_head_us0)
                r8, J8 = terms.c8_residuals(self.profile, m.tumour(pose), self.tfaces, T,
                                             fov=self.fov)
                Jp = m.chain(J8, pre.tumour_vertices, m.W3_tumour, pose) if jac else None
                out.append(Block("C8", o.lambda8 * 1e6, r8, Jp))
            return out

        return fn

    def profile_cam(self, xi: FloatArray, theta: float, e: float) -> FloatArray:
        """(P, 3) the US profile points (inside the field of view) in cam at (xi, theta, e)."""
        return terms.us_points_cam(self.profile, terms.T_cam_us(xi, theta, e, self.us.T_head_us0))

    def c9_blocks(self, xi: FloatArray, theta: float, e: float, lam: float):
        """Residual function of C9 for this image's profile placed at (xi, theta, e), mm."""
        m = self.model
        Q = self.profile_cam(xi, theta, e)

        def fn(pose: Pose, jac: bool = True) -> list[Block]:
            r, J = terms.c9_residuals(Q, m.tumour(pose), self.tfaces)
            Jp = m.chain(J, m.preop.tumour_vertices, m.W3_tumour, pose) if jac else None
            return [Block("C9", lam * 1e6, r, Jp)]

        return fn

    def c10_blocks(self, xi: FloatArray, theta: float, e: float, lam: float):
        """Residual function of C10 for this image's vessel walls at (xi, theta, e), mm: one
        block per vessel, its wall points to its model surface."""
        m = self.model
        T = terms.T_cam_us(xi, theta, e, self.us.T_head_us0)
        walls = [(faces, terms.us_points_cam(p, T)) for _, faces, p in self.walls]

        def fn(pose: Pose, jac: bool = True) -> list[Block]:
            V = m.vessels(pose)
            out = []
            for faces, Q in walls:
                r, J = terms.c9_residuals(Q, V, faces)
                Jp = m.chain(J, m.preop.vessel_vertices, m.W3_vessels, pose) if jac else None
                out.append(Block("C10", lam * 1e6, r, Jp))
            return out

        return fn

    def combined(self, *fns):
        def fn(pose: Pose, jac: bool = True) -> list[Block]:
            return [b for f in fns for b in f(pose, jac)]

        return fn


def register(model: DeformableModel, ann: ImageAnnotations, K: FloatArray,
             T_cam_preop_init: FloatArray, probe_contour: FloatArray, xi0: FloatArray,
             us: UltrasoundObservation, probe: ProbeModel | None = None,
             options: RefineOptions | None = None, base: BaseResult | None = None,
             theta0: float | None = None) -> RefineResult:
    """Algorithm 5 from the base method's inputs plus the probe and the ultrasound.

    Args:
        model: the deformable preop model. ann: image annotations (undistorted px). K: (3, 3).
        T_cam_preop_init: (4, 4) initial rigid placement for the base method.
        probe_contour: (N, 2) probe-head silhouette points, undistorted px (C3).
        xi0: (5,) the 5-DoF pose from LUP (line 2; see `xi_from_lup`).
        us: the ultrasound tumour annotation. probe: geometry. options: RefineOptions
            (max_rounds = 0 stops after the initialisation, lines 1-4: "base + contact").
        base: a result of `reg_prp_to_lap` for these inputs, to skip line 1.
        theta0: the sixth DoF from the probe's shaft (LUP*, thesis 4.3.1: with lever l2 at
            rest the imaging plane contains the head and shaft axes), with xi0 the LUP*
            pose; None: theta from C6 (line 4). With it, line 2.5 is skipped (the shaft
            already fixes LUP's two-fold ambiguity) and line 4 keeps theta0.

    Returns:
        RefineResult with the costs of each term per round and the flags.
    """
    o = options or RefineOptions()
    pr = probe or ProbeModel()
    t0 = time.perf_counter()
    K = np.asarray(K, dtype=np.float64)
    # Line 1: the base method.
    base = base or reg_prp_to_lap(model, ann, K, T_cam_preop_init, o.base)
    xi = np.asarray(xi0, dtype=np.float64).copy()
    if not base.ok:
        return RefineResult(False, f"base: {base.reason}", [], base.pose, xi, 0.0, 0.0,
                            model.tumour(base.pose), base_pose=base.pose, init_xi=xi.copy(),
                            seconds=time.perf_counter() - t0, history=base.history)
    prob = _Problem(model, ann, K, probe_contour, us, pr, o)
    flags = [] if prob.has_tumour else ["no_us_tumour"]
    hist = base.history
    pose = base.pose
    fn2, _ = c2_blocks(model, ann, K, o.lambda2, o.base.px_scale)
    w1 = o.base.c1_weight

    def sixth_dof(pose: Pose, xi: FloatArray) -> float:
        """theta: the given theta0, else argmin C6 on the model at `pose`."""
        return _best_theta(prob, pose, xi) if theta0 is None else float(theta0)

    with single_threaded_blas():
        # Line 2.5 (not in the thesis): C3 pins xi only up to LUP's two-fold ambiguity (a tilt
        # of the head about m = tip x h with a depth change images the same contour); the
        # pose where the probe touches the liver model (at the contact margin) is kept.
        if not prob.c3_mean_px(xi) <= o.max_c3_px:
            theta = sixth_dof(pose, xi)
            return RefineResult(True, "", [*flags, "probe_unreliable"], pose, xi, theta, 0.0,
                                model.tumour(pose), [prob.costs(pose, xi, theta, 0.0)],
                                base.pose, np.asarray(xi0, dtype=np.float64).copy(),
                                time.perf_counter() - t0, hist)
        if o.lup_tilts_deg > 0 and theta0 is None:
            xi = _lup_branch(prob, pose, xi, o)
        theta = sixth_dof(pose, xi)
        if not -_contact_mm(prob, pose, xi, theta) <= 1e3 * o.max_penetration:
            # The probe lies deeper in the base model than any indentation: the probe pose
            # (or the base model under it) is wrong, and the contact terms cannot say which.
            return RefineResult(True, "", [*flags, "probe_unreliable"], pose, xi, theta, 0.0,
                                model.tumour(pose), [prob.costs(pose, xi, theta, 0.0)],
                                base.pose, np.asarray(xi0, dtype=np.float64).copy(),
                                time.perf_counter() - t0, hist)
        # Line 3: probe-liver contact (D; xi stays as C3 and line 2.5 pinned it).
        fn = prob.combined(fn2, prob.contact_blocks(xi, theta, 0.0, with_tumour=False))
        pose, hist = levenberg_marquardt(model, pose, fn, w1=w1, free=o.gn_free,
                                         max_iter=o.gn_iterations, history=hist)
        # Line 4: theta from the transducer-liver orientation C6 (or the shaft's), e = 0.
        theta, e = sixth_dof(pose, xi), 0.0
        if prob.has_vessels and prob.drop_far_vessels(pose, xi, theta, e, o.vessel_gate_mm):
            flags.append("vessel_far")
        rounds = [prob.costs(pose, xi, theta, e)]
        converged = False
        for k in range(o.max_rounds):
            # Line 7: differential evolution on (xi, theta, e) for lambda3 C3 + the US terms.
            if prob.has_tumour:
                xi, theta, e = _de_step(prob, pose, xi, theta, e, o, seed=o.seed + k)
            # Lines 8-9: Gauss-Newton on D for C1 + l2 C2 + l4 C4 + l5 C5 + l8 C8 (+ l9 C9,
            # + l10 C10).
            U_prev = pose.U.copy()
            fns = [fn2, prob.contact_blocks(xi, theta, e, with_tumour=True)]
            if o.lambda9 > 0 and prob.has_tumour:
                fns.append(prob.c9_blocks(xi, theta, e, o.lambda9 / len(prob.profile)))
            if o.lambda10 > 0 and prob.has_vessels:
                fns.append(prob.c10_blocks(xi, theta, e, o.lambda10 / prob.n_wall))
            fn9 = prob.combined(*fns)
            pose, hist = levenberg_marquardt(model, pose, fn9, w1=w1, free=o.gn_free,
                                             max_iter=o.gn_iterations, history=hist)
            if k == 0 and prob.has_tumour and o.mirror_min_mm is not None:
                pose, hist, mirrored = _other_side(prob, pose, xi, theta, e, fn9, o, hist)
                if mirrored:
                    flags.append("mirrored")
            rounds.append(prob.costs(pose, xi, theta, e))
            # Line 10: convergence on the control-node displacements.
            settled = (not prob.has_tumour or o.converge_c8_mm is None
                       or rounds[-1]["C8"] <= o.converge_c8_mm)
            if 1e3 * np.linalg.norm(pose.U - U_prev) < o.tau_mm and settled:
                converged = True
                break
    if not converged and o.max_rounds > 0:
        flags.append("not_converged")
    tum = model.tumour(pose)
    ratio = prob.depth_ratio(tum, xi, theta, e) if prob.has_tumour else None
    section = prob.section_ratio(tum, xi, theta, e) if prob.has_tumour else None
    tfaces = model.preop.tumour_faces
    vol = enclosed_volume(tum, tfaces) / enclosed_volume(model.preop.tumour_vertices, tfaces)
    # Only a refinement that fitted the ultrasound (lines 5-11) can say the preop tumour does
    # not match it; after lines 1-4 alone a mismatch is the start's misalignment. A sliver
    # of a profile does not size the tumour, so the volume it was fitted to is not tested.
    if (prob.has_tumour and o.max_rounds > 0
            and tumour_mismatch(rounds[-1].get("C7", 0.0), ratio, o,
                                vol if prob.sized else None, section)):
        flags.append("tumour_mismatch")
    return RefineResult(True, "", flags, pose, xi, float(theta), float(e), tum, rounds,
                        base.pose, np.asarray(xi0, dtype=np.float64).copy(),
                        time.perf_counter() - t0, hist, ratio, vol, section)


def _other_side(prob: _Problem, pose: Pose, xi: FloatArray, theta: float, e: float,
                fn: ResidualFn, o: RefineOptions, hist: SolveHistory
                ) -> tuple[Pose, SolveHistory, bool]:
    """Round 1's line 9 once more, and from the tumour mirrored across the US plane.

    The US profile is one section of the tumour, and a tumour matches it with its centre on
    either side of the plane. Which side line 9 reaches depends on where the tumour starts
    (a model tumour that starts on the plane goes either way, p1_pneumo in docs). When the
    model tumour's centroid at `pose` (line 9's result) lies more than o.mirror_min_mm off
    the plane, line 9 continues from `pose` and also runs from `pose` with the tumour
    mirrored: its control nodes (`_shift_tumour`) moved across the plane by twice the
    offset. Both get o.mirror_iterations more; the lower line-9 cost is kept (True: the
    mirrored one).
    """
    T = terms.T_cam_us(xi, theta, e, prob.us.T_head_us0)
    offset = float((prob.model.tumour(pose).mean(axis=0) - T[:3, 3]) @ T[:3, 2])
    if 1e3 * abs(offset) < o.mirror_min_mm:
        return pose, hist, False
    kw = {"w1": o.base.c1_weight, "free": o.gn_free, "max_iter": o.mirror_iterations}
    mirror = _shift_tumour(prob.model, pose, -2.0 * offset * T[:3, 2])
    other = SolveHistory(list(hist.costs), hist.iterations, hist.seconds)
    pose, hist = levenberg_marquardt(prob.model, pose, fn, history=hist, **kw)
    mirror, other = levenberg_marquardt(prob.model, mirror, fn, history=other, **kw)
    if other.costs[-1]["total"] < hist.costs[-1]["total"]:
        return mirror, other, True
    return pose, hist, False


def _shift_tumour(model: DeformableModel, pose: Pose, shift: FloatArray) -> Pose:
    """`pose` with the control nodes that move the tumour displaced by `shift` (cam, m): the
    tumour moves rigidly by it (the blend weights sum to one), the tissue about it less."""
    idx = np.unique(model.W_tumour.indices)
    U = pose.U.copy()
    U[idx] += pose.R.T @ shift
    return replace(pose, U=U)


def e_range(probe: ProbeModel, fov: terms.FieldOfView | FloatArray | None,
            bounds: tuple[float, float]) -> tuple[float, float]:
    """The extrinsics e (m) in `bounds` for which the image's aperture lies on the head's
    cylinder: us_start + e >= 0 and us_start + e + width <= head_length (the fov's width).
    A wider shift would put transducer elements beyond the tip or the articulation."""
    lo, hi = bounds
    if fov is None:
        return lo, hi
    lo = max(lo, -probe.us_start)
    hi = min(hi, probe.head_length - probe.us_start - terms.as_fov(fov).width)
    return (lo, hi) if lo <= hi else (0.0, 0.0)


def tumour_mismatch(c7_mm: float, depth_ratio: float | None, o: RefineOptions,
                    volume_ratio: float | None = 1.0, section_ratio: float | None = None
                    ) -> bool:
    """Thesis 5.4.4: the preop tumour does not match the US profile (AR should not be
    shown) when C7 (mm) stays above o.mismatch_mm, the depth extents differ by more than
    the factor o.mismatch_size (`_Problem.depth_ratio`), the registered tumour's volume is
    off the preop one's by more than o.mismatch_volume, or the profile is deeper than every
    cut of the preop tumour by more than o.mismatch_grown (`_Problem.section_ratio`). A
    ratio that is None was not measured."""
    if c7_mm > o.mismatch_mm:
        return True
    if volume_ratio is not None and abs(volume_ratio - 1.0) > o.mismatch_volume:
        return True
    if section_ratio is not None and section_ratio > 1.0 + o.mismatch_grown:
        return True
    return bool(depth_ratio is not None
                and abs(np.log(depth_ratio)) > np.log1p(o.mismatch_size))


def _contact_mm(prob: _Problem, pose: Pose, xi: FloatArray, theta: float) -> float:
    """Signed distance of the probe sample nearest the liver model, mm (< 0: inside)."""
    P = terms.probe_points_cam(xi, theta, prob.samples)
    return 1e3 * float(query_surface(P, prob.model.surface(pose), prob.faces).signed.min())


def _lup_branch(prob: _Problem, pose: Pose, xi: FloatArray, o: RefineOptions) -> FloatArray:
    """Line 2.5: the LUP pose on the branch of C3's ambiguity where the probe touches the liver.

    The head axis h is tilted about m = unit(tip x h) by phi on a grid (+-o.lup_tilts_deg);
    for each phi the tip minimising C3 is found (Nelder-Mead, warm-started from the
    neighbouring phi). Among the poses whose C3 is within o.lup_c3_tol_px of the best, the
    one whose probe is nearest to touching the liver model at o.contact_gap (`_contact_mm`,
    theta from C6) is returned; the LUP pose itself is a candidate.
    """
    x0 = np.asarray(xi, dtype=np.float64)
    h = head_pose(x0, 0.0)[:3, 2]
    tip0 = x0[2:].copy()
    m = np.cross(tip0, h)
    if np.linalg.norm(m) < 1e-9 or len(prob.contour) == 0:
        return x0
    m /= np.linalg.norm(m)

    def c3(tip: FloatArray, axis: FloatArray) -> float:
        v = prob.c3_mean_px(xi_from_axis(tip, axis))
        return v if np.isfinite(v) else 1e6

    step = np.radians(o.lup_tilt_step_deg)
    simplex = np.vstack([np.zeros(3), 0.5 * np.eye(3)])  # tip offsets, mm
    n = int(round(o.lup_tilts_deg / o.lup_tilt_step_deg))
    cand: dict[int, tuple[float, FloatArray]] = {0: (prob.c3_mean_px(x0), x0)}
    for sign in (1, -1):
        tip = tip0.copy()
        for k in range(1, n + 1):
            phi = sign * k * step
            axis = np.cos(phi) * h + np.sin(phi) * np.cross(m, h)
            r = minimize(lambda d, a=axis, t=tip: c3(t + 1e-3 * d, a), np.zeros(3),
                         method="Nelder-Mead",
                         options={"xatol": 0.02, "fatol": 1e-3, "initial_simplex": simplex})
            tip = tip + 1e-3 * r.x
            cand[sign * k] = (float(r.fun), xi_from_axis(tip, axis))
    ks = sorted(cand)
    c = np.array([cand[k][0] for k in ks])
    near = [k for k, ck in zip(ks, c, strict=True) if ck <= c.min() + o.lup_c3_tol_px]
    score = [abs(_contact_mm(prob, pose, cand[k][1], _best_theta(prob, pose, cand[k][1]))
                 - 1e3 * o.contact_gap) for k in near]
    return cand[near[int(np.argmin(score))]][1].copy()


def _best_theta(prob: _Problem, pose: Pose, xi: FloatArray) -> float:
    """Line 4: theta = argmin C6 (1 deg grid over the circle, then a bounded refinement)."""
    V = prob.model.surface(pose)
    grid = np.radians(np.arange(0.0, 360.0, 2.0)) - np.pi
    # All grid angles in one surface query (C6 summed per angle).
    P = np.vstack([terms.probe_points_cam(xi, t, prob.trans) for t in grid])
    nrm = query_surface(P, V, prob.faces).normal.reshape(len(grid), -1, 3)
    U = np.array([terms.transducer_direction(xi, t) for t in grid])
    c = np.arccos(np.clip(np.einsum("gpi,gi->gp", nrm, U), -1.0, 1.0)).sum(axis=1)
    t0 = float(grid[int(np.argmin(c))])
    res = minimize_scalar(lambda t: terms.c6_transducer_orientation(xi, t, prob.trans, V,
                                                                    prob.faces),
                          bounds=(t0 - np.radians(2), t0 + np.radians(2)), method="bounded",
                          options={"xatol": 1e-4})
    return float(np.angle(np.exp(1j * res.x)))  # in [-pi, pi]


def _de_step(prob: _Problem, pose: Pose, xi: FloatArray, theta: float, e: float,
             o: RefineOptions, seed: int) -> tuple[FloatArray, float, float]:
    """Line 7: (xi, theta, e) = argmin de_lambda7 C7 + lambda3 C3 (mean px) + de_lambda8 C8
    + de_lambda9 C9 + de_lambda10 C10 (C7-C10 in mm, at the round's D) + the prior about the
    current pose, by differential evolution (e within `e_range`)."""
    tum = prob.model.tumour(pose)
    tum_index = SurfaceIndex(tum, prob.tfaces)
    ves = prob.vessel_surfaces(pose) if prob.has_vessels and o.de_lambda10 > 0 else None
    da, dt = o.xi_bounds
    e_lo, e_hi = e_range(prob.probe, prob.fov, o.e_bounds)
    e_hi = max(e_hi, e_lo + 1e-9)  # the DE needs a box of non-zero width
    lo = np.concatenate([xi - [da, da, dt, dt, dt], [theta - o.theta_bound, e_lo]])
    hi = np.concatenate([xi + [da, da, dt, dt, dt], [theta + o.theta_bound, e_hi]])
    e = float(np.clip(e, e_lo, e_hi))

    x0 = np.concatenate([xi, [theta, e]])
    if o.de_prior_sigma is None:
        w = np.zeros(7)
    else:
        sa, st, sth, se = o.de_prior_sigma
        w = 1.0 / np.array([sa, sa, st, st, st, sth, se]) ** 2

    def f(x: FloatArray) -> float:
        c3 = prob.c3_mean_px(x[:5])
        if not np.isfinite(c3):
            return 1e9
        cost = o.lambda3 * c3 + float(w @ (x - x0) ** 2)
        if o.de_lambda7 > 0 or o.de_lambda8 > 0:
            c7, c8 = prob.c78_mm(tum, x[:5], x[5], x[6])
            cost += o.de_lambda7 * c7 + o.de_lambda8 * c8
        if o.de_lambda9 > 0:
            cost += o.de_lambda9 * prob.c9_mm(tum_index, x[:5], x[5], x[6])
        if ves is not None:
            cost += o.de_lambda10 * prob.c10_mm(ves, x[:5], x[5], x[6])
        return cost

    res = differential_evolution(f, list(zip(lo, hi, strict=True)), x0=x0, maxiter=o.de_maxiter,
                                 popsize=o.de_popsize, seed=seed, polish=False, tol=1e-6)
    best = res.x if res.fun <= f(x0) else x0
    return best[:5].copy(), float(best[5]), float(best[6])


def xi_from_lup(tip: FloatArray, axis: FloatArray) -> FloatArray:
    """(5,) xi of a LUP result (tip centre and head axis, cam frame)."""
    return xi_from_axis(tip, axis)


def theta_of(T_cam_head: FloatArray, xi: FloatArray) -> float:
    """The sixth DoF theta with head_pose(xi, theta)[:3, 0] closest to T_cam_head's +x."""
    R0 = head_pose(xi, 0.0)[:3, :3]
    x = np.asarray(T_cam_head)[:3, 0]
    return float(np.arctan2(x @ R0[:, 1], x @ R0[:, 0]))
