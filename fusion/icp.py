"""The paper's constrained, axis-biased ICP for one vertebra (and for the fixed-level chain correction).

Each iteration matches cloud points to the model surface (scipy KD-tree over surface samples in the
vertebra's own frame, so a pose change costs one transform of the cloud), weights them robustly
(Tukey's biweight with a MAD scale, so outliers and spurious echoes drop out), solves a small rigid
step about the vertebra's centroid, then constrains it as the paper does:

    |Theta| <= Theta_step, |t| <= t_step                          (step limits)
    t' = w_t_par (t.v) v + w_t_perp [t - (t.v) v]                 (axis bias, translation)
    R' = R(u, w_r_par theta_par) R(u_perp, w_r_perp theta_perp)   (axis bias, rotation)
    T  <- T~ T, with the accumulated correction kept in a trust region around the start.

Correspondences run from cloud to model, because the cloud covers only the part of the bone the probe
saw while the model is complete (partial coverage must not pull the model).
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from spinemotion.geometry import axis_angle, inv, log_se3, make_T


class IcpParams(BaseModel):
    """Step limits, axis-bias weights, trust region and robustness of the constrained ICP."""

    model_config = ConfigDict(extra="forbid")

    max_iterations: int = Field(40, ge=1, le=500)
    step_rotation: float = Field(np.radians(2.0), gt=0)  # Theta_max per iteration, rad
    step_translation: float = Field(2e-3, gt=0)  # t_max per iteration, m
    w_t_parallel: float = Field(1.0, ge=0, le=1)
    w_t_perp: float = Field(0.7, ge=0, le=1)
    w_r_parallel: float = Field(1.0, ge=0, le=1)
    w_r_perp: float = Field(0.7, ge=0, le=1)
    trust_rotation: float = Field(np.radians(10.0), gt=0)  # bound of the accumulated correction
    trust_translation: float = Field(10e-3, gt=0)
    metric: str = Field("point_to_plane", pattern="^(point_to_plane|point_to_point)$")
    tukey_c: float = Field(4.685, gt=0)
    scale_floor: float = Field(0.4e-3, gt=0)  # lower bound of the robust scale, m
    max_distance: float = Field(10e-3, gt=0)  # correspondences farther are ignored
    # degeneracy-aware step (Zhang, Kaess & Singh, ICRA 2016): directions whose information is below
    # this fraction of the strongest are not moved (a partly seen vertebra slides along them); 0: off
    degeneracy_ratio: float = Field(0.02, ge=0, lt=1)
    rotation_length: float = Field(20e-3, gt=0)  # m: makes rotations and translations comparable
    min_points: int = Field(30, ge=6)
    tol_rotation: float = Field(np.radians(0.005), gt=0)
    tol_translation: float = Field(2e-6, gt=0)


class SurfaceTarget:
    """A vertebra's surface samples and normals in its frame Lk, with their KD-tree."""

    def __init__(self, samples_L: np.ndarray, normals_L: np.ndarray) -> None:
        self.samples = np.asarray(samples_L, dtype=float)
        self.normals = np.asarray(normals_L, dtype=float)
        self.tree = cKDTree(self.samples)

    def match(
        self, points_C: np.ndarray, T_C_L: np.ndarray, bound: float = np.inf
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest samples of points, returned in C: (distances, sample points, normals).

        With a `bound`, points without a sample that near get distance inf (and a dummy sample):
        the KD-tree prunes its search there, which is most of the cost for far-off points.
        """
        q = points_C @ T_C_L[:3, :3] - T_C_L[:3, :3].T @ T_C_L[:3, 3]  # into Lk
        dist, idx = self.tree.query(q, distance_upper_bound=bound)
        idx = np.minimum(idx, len(self.samples) - 1)
        R, t = T_C_L[:3, :3], T_C_L[:3, 3]
        return dist, self.samples[idx] @ R.T + t, self.normals[idx] @ R.T


def tukey_weights(residuals: np.ndarray, c: float, scale_floor: float) -> np.ndarray:
    """Tukey biweight with a MAD scale; the floor keeps a near-perfect fit from rejecting everything."""
    scale = max(1.4826 * float(np.median(np.abs(residuals))), scale_floor)
    r = residuals / (c * scale)
    return np.where(np.abs(r) < 1.0, (1.0 - r**2) ** 2, 0.0)


def solve_step(
    model_pts: np.ndarray,
    normals: np.ndarray,
    cloud_pts: np.ndarray,
    weights: np.ndarray,
    centre: np.ndarray,
    metric: str,
    degeneracy_ratio: float = 0.0,
    rotation_length: float = 20e-3,
) -> tuple[np.ndarray, np.ndarray]:
    """Rotation vector and translation (about `centre`) moving model points onto the cloud.

    Point-to-plane steps are solved in the eigenbasis of the (scaled) normal matrix, and directions
    with less than `degeneracy_ratio` of the strongest eigenvalue are left where they are: the
    least-squares step there is fitted noise (a patch of one end of a vertebra pins it poorly).
    """
    x, y = model_pts - centre, cloud_pts - centre
    if metric == "point_to_plane":
        # n . (x + w x x + t - y) = 0, linearised in (w, t): rows [x x n, n]; rotations scaled by a
        # length so that the eigenvalues compare like with like
        A = np.hstack([np.cross(x, normals) / rotation_length, normals])
        b = np.einsum("ij,ij->i", normals, y - x)
        sw = np.sqrt(weights)[:, None]
        H = (A * sw).T @ (A * sw)
        values, vectors = np.linalg.eigh(H)
        keep = values > max(degeneracy_ratio * values[-1], 1e-12 * max(values[-1], 1e-30))
        g = vectors.T @ ((A * sw).T @ (b * sw[:, 0]))
        xi = vectors[:, keep] @ (g[keep] / values[keep])
        return xi[:3] / rotation_length, xi[3:]
    wsum = weights.sum()
    mx, my = weights @ x / wsum, weights @ y / wsum
    S = ((x - mx) * weights[:, None]).T @ (y - my)
    U, _, Vt = np.linalg.svd(S)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return Rotation.from_matrix(R).as_rotvec(), my - R @ mx


def constrain_step(
    rotvec: np.ndarray, t: np.ndarray, u: np.ndarray, v: np.ndarray, p: IcpParams
) -> tuple[np.ndarray, np.ndarray]:
    """Step limits, then the paper's axis bias: returns (R', t')."""
    angle = np.linalg.norm(rotvec)
    if angle > p.step_rotation:
        rotvec = rotvec * (p.step_rotation / angle)
    norm_t = np.linalg.norm(t)
    if norm_t > p.step_translation:
        t = t * (p.step_translation / norm_t)
    t_par = float(t @ v) * v
    t_new = p.w_t_parallel * t_par + p.w_t_perp * (t - t_par)
    theta_par = float(rotvec @ u)
    perp = rotvec - theta_par * u
    theta_perp = float(np.linalg.norm(perp))
    R = axis_angle(u, p.w_r_parallel * theta_par)
    if theta_perp > 1e-12:
        R = R @ axis_angle(perp / theta_perp, p.w_r_perp * theta_perp)
    return R, t_new


def clip_to_trust_region(T: np.ndarray, T_start: np.ndarray, centre: np.ndarray, p: IcpParams) -> np.ndarray:
    """Scales the accumulated correction (about the start centroid) back into the trust region."""
    P = make_T(t=centre)
    correction = inv(P) @ T @ inv(T_start) @ P
    xi = log_se3(correction)
    angle, shift = np.linalg.norm(xi[3:]), np.linalg.norm(correction[:3, 3])
    scale = min(
        1.0, p.trust_rotation / angle if angle > 0 else 1.0, p.trust_translation / shift if shift > 0 else 1.0
    )
    if scale >= 1.0:
        return T
    from spinemotion.geometry import exp_se3

    return P @ exp_se3(xi * scale) @ inv(P) @ T_start


def constrained_icp(
    target: SurfaceTarget,
    points_C: np.ndarray,
    T_start: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    params: IcpParams,
    T_trust: np.ndarray | None = None,
) -> tuple[np.ndarray, dict]:
    """Registers one vertebra (pose T_C_L) to its cloud points; returns the pose and a report.

    The trust region lies around `T_trust` (default: the start), so a run continued from an
    earlier fit keeps that fit's bound."""
    T = np.array(T_start, dtype=float)
    T_trust = T if T_trust is None else np.asarray(T_trust, dtype=float)
    report = {"iterations": 0, "converged": False, "inliers": 0, "points": len(points_C)}
    if len(points_C) < params.min_points:
        report["skipped"] = f"{len(points_C)} points < min_points {params.min_points}"
        return T, report
    centre_start = T_trust[:3, 3].copy()
    for iteration in range(1, params.max_iterations + 1):
        dist, model_pts, normals = target.match(points_C, T, params.max_distance)
        near = dist < params.max_distance
        if near.sum() < params.min_points:
            report["skipped"] = "too few correspondences within max_distance"
            break
        residual = (
            np.einsum("ij,ij->i", normals[near], points_C[near] - model_pts[near])
            if params.metric == "point_to_plane"
            else dist[near]
        )
        weights = tukey_weights(residual, params.tukey_c, params.scale_floor)
        if weights.sum() < params.min_points * 0.25:
            report["skipped"] = "robust weights rejected almost every correspondence"
            break
        centre = T[:3, 3]
        rotvec, t = solve_step(
            model_pts[near], normals[near], points_C[near], weights, centre, params.metric,
            params.degeneracy_ratio, params.rotation_length,
        )
        R, t = constrain_step(rotvec, t, u, v, params)
        step = make_T(t=centre + t) @ make_T(R) @ make_T(t=-centre)
        T = clip_to_trust_region(step @ T, T_trust, centre_start, params)
        report.update(iterations=iteration, inliers=int((weights > 0).sum()))
        if (
            np.linalg.norm(Rotation.from_matrix(R).as_rotvec()) < params.tol_rotation
            and np.linalg.norm(t) < params.tol_translation
        ):
            report["converged"] = True
            break
    return T, report
