"""B-mode simulator of a linear probe looking into the phantom, with the bone-surface label.

Image frame U (DESIGN.md): origin at the top-left pixel, x along the columns (the array), y along
depth (the beam), z out of plane; pixel (row r, column c) is at (c * dx, r * dy, 0) in U.

Per frame: each scan line runs down +y from its element. Where the element has no coupling (air)
the line shows only ring-down. The first bone surface along a line reflects strongly, more the more
head-on the beam meets it (specular cos^n plus diffuse cos), and casts a shadow; soft tissue
(gelatin) gives fully developed speckle from a 3D scatterer field anchored in the tissue (value
noise at the tissue point's neutral position, which follows the nearby vertebrae), convolved with an
axial Gabor and a depth-dependent lateral Gaussian point-spread function; water scatters almost
nothing. Attenuation in gelatin and time-gain compensation set the depth profile; electronic noise
and log compression finish it. Everything is vectorised over pixels: no per-pixel Python loop.
Not modelled: elevation beam width (the slice is the plane z = 0), refraction, reverberation between
bone surfaces, side lobes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial.transform import Rotation

from spinemotion.geometry import inv, is_rigid, make_T, transform_points
from spinemotion.mock_hw.phantom.phantom import Phantom


class ProbeParams(BaseModel):
    """A linear probe and its imaging settings; defaults near a 12L3 at lumbar depth (metres, Hz)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    width_m: float = Field(0.038, gt=0)
    depth_m: float = Field(0.07, gt=0)
    columns: int = Field(256, ge=16, le=2048)
    rows: int = Field(256, ge=16, le=2048)
    frequency_hz: float = Field(7.5e6, gt=0)
    axial_fwhm_m: float = Field(0.35e-3, gt=0)
    lateral_fwhm_m: float = Field(0.6e-3, gt=0)  # at the focus
    lateral_fwhm_far_m: float = Field(1.4e-3, gt=0)  # a depth of field away from it
    focus_depth_m: float = Field(0.04, gt=0)
    depth_of_field_m: float = Field(0.025, gt=0)
    attenuation_db_cm_mhz: float = Field(0.5, ge=0)  # gelatin with scatterers
    tgc_compensation: float = Field(0.85, ge=0, le=1.5)
    gain_db: float = 0.0
    dynamic_range_db: float = Field(60.0, gt=10)
    scatterer_spacing_m: float = Field(0.15e-3, gt=0)
    tissue_echo: float = Field(0.03, ge=0)  # gelatin speckle amplitude, bone head-on = 1
    water_echo: float = Field(0.001, ge=0)
    interface_echo: float = Field(0.03, ge=0)  # water-gelatin surface
    bone_specular: float = Field(0.85, ge=0)
    specular_exponent: float = Field(3.0, gt=0)
    bone_diffuse: float = Field(0.2, ge=0)
    bone_roughness: float = Field(0.35, ge=0, le=1)  # speckle-like variation along the bone echo
    bone_transmission: float = Field(0.01, ge=0, le=1)  # amplitude below the first bone surface
    bone_tail_m: float = Field(1.0e-3, gt=0)  # the echo's decay into the bone
    electronic_noise: float = Field(2e-5, ge=0)
    label_thickness_m: float = Field(0.8e-3, gt=0)
    visibility_cos: float = Field(0.3, ge=0, le=1)  # label where the beam meets bone within ~72 deg
    spurious_echo_frame_fraction: float = Field(0.0, ge=0, le=1)  # the noise level's artefact rate

    @property
    def spacing_m(self) -> tuple[float, float]:
        """(along columns, along depth) metres per pixel."""
        return self.width_m / self.columns, self.depth_m / self.rows


@dataclass
class BModeFrame:
    """One simulated frame with the ground truth behind it (per column: first bone hit)."""

    image: np.ndarray  # uint8 (rows, columns)
    label: np.ndarray | None  # uint8: 0, or the 1-based index from the top of the vertebra (None: not asked)
    bone_depth_m: np.ndarray  # (columns,) depth of the first bone surface, NaN where none
    bone_level: np.ndarray  # (columns,) uint8 index of that vertebra, 0 where none
    incidence_cos: np.ndarray  # (columns,) cos of the angle between beam and surface normal
    coupled: np.ndarray  # (columns,) bool: the element has acoustic contact
    spurious_boxes: list[tuple[int, int, int, int]] = field(default_factory=list)  # r0, c0, r1, c1


def probe_for_noise(level, probe: ProbeParams | None = None) -> ProbeParams:
    """The probe settings with a noise level's image artefacts (a name or a noise.NoiseLevel)."""
    from spinemotion.mock_hw.noise import noise_level

    rate = noise_level(level).spurious_echo_frame_fraction
    return (probe or ProbeParams()).model_copy(update={"spurious_echo_frame_fraction": rate})


class _GainAt:
    """`gain[rows, cols]` of `_gain` evaluated at just those pixels."""

    def __init__(self, sim: BModeSimulator, media: dict[str, np.ndarray]) -> None:
        self.sim, self.media = sim, media

    def __getitem__(self, index: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        rows, cols = (np.asarray(i) for i in index)
        gel_in, gel_out = self.media["gel_in"][cols], self.media["gel_out"][cols]
        path = np.clip(self.sim.depths[rows] - gel_in, 0.0, np.maximum(gel_out - gel_in, 0.0))
        return np.exp(np.float32(-2.0 * self.sim.alpha) * path) * self.sim.tgc[rows, 0]


def _plane_to(A: np.ndarray, b: np.ndarray, points_U: np.ndarray) -> np.ndarray:
    """(3, N) = A @ p + b for image points p = (x, y, 0), elementwise.

    Written out because numpy's matmul hands (N, 3) @ (3, 3) to a multithreaded BLAS, which thrashes
    when the process is pinned to one core (the B-mode goal is per core).
    """
    A, b = A.astype(np.float32), b.astype(np.float32)
    x, y = points_U[:, 0], points_U[:, 1]
    return np.stack([A[i, 0] * x + A[i, 1] * y + b[i] for i in range(3)])


def probe_pose(
    phantom: Phantom,
    z_P: float,
    y_P: float = 0.0,
    orientation: str = "transverse",
    press_m: float = 0.0,
    tilt_rad: float = 0.0,
) -> np.ndarray:
    """T_P_U of a probe on the gelatin surface looking along +x_P, centred at (y, z).

    `transverse` puts the array across the spine (image x = -y_P, patient's right on the left),
    `longitudinal` along it (image x = -z_P, head on the left); `press_m` pushes the face in,
    `tilt_rad` rocks the probe about its array-normal axis (out-of-plane tilt).
    """
    width = ProbeParams().width_m
    depth_dir = np.array([1.0, 0.0, 0.0])
    if orientation == "transverse":
        across = np.array([0.0, -1.0, 0.0])
    elif orientation == "longitudinal":
        across = np.array([0.0, 0.0, -1.0])
    else:
        raise ValueError(f"orientation must be transverse or longitudinal, got {orientation!r}")
    R = np.stack([across, depth_dir, np.cross(across, depth_dir)], axis=1)
    if tilt_rad:
        R = Rotation.from_rotvec(across * tilt_rad).as_matrix() @ R
    centre = np.array([float(phantom.surface_x(y_P, z_P)) + press_m, y_P, z_P])
    return make_T(R, centre - R[:, 0] * width / 2)


class BModeSimulator:
    """Renders frames of one phantom; speckle is fixed by `seed` (the tissue's scatterers)."""

    def __init__(self, phantom: Phantom, probe: ProbeParams | None = None, seed: int = 0) -> None:
        self.phantom = phantom
        self.probe = probe or ProbeParams()
        self.rng = np.random.default_rng(seed + 7919)
        p = self.probe
        self.dx, self.dy = p.spacing_m
        H, W = p.rows, p.columns
        self.depths = (np.arange(H) * self.dy).astype(np.float32)
        self.lateral = np.arange(W) * self.dx
        self.grid_U = self._grid(self.lateral)
        # soft tissue is sampled on every `step`-th line (offset by half a pixel so that cv2.resize
        # maps it back exactly): the lateral PSF is several pixels wide, so nothing is lost
        to_sigma = 1.0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))
        self.step = int(max(1, min(4, math.floor(p.lateral_fwhm_m * to_sigma / self.dx / 0.8))))
        self.tissue_lateral = (np.arange(W // self.step) * self.step + 0.5 * (self.step - 1)) * self.dx
        self.tissue_U = self._grid(self.tissue_lateral)
        tex_rng = np.random.default_rng(seed)
        self.texture = tex_rng.standard_normal((128, 128, 128)).astype(np.float32)
        wrapped = np.pad(self.texture, ((0, 1), (0, 1), (0, 1)), mode="wrap")
        # each voxel with its +z neighbour, as one complex64: a gather fetches both (_scatterers)
        self._texture_z_pairs = np.ascontiguousarray(
            np.stack([wrapped[:, :, :-1], wrapped[:, :, 1:]], axis=-1)
        ).view(np.complex64)[..., 0]
        # a generic rotation keeps the texture's period out of axis-aligned image planes
        self.R_tex = Rotation.from_rotvec(tex_rng.normal(0, 1, 3)).as_matrix() / p.scatterer_spacing_m
        self._kernels()
        self.alpha = p.attenuation_db_cm_mhz * (p.frequency_hz / 1e6) * 100.0 * math.log(10.0) / 20.0  # Np/m
        self.tgc = np.exp(2.0 * self.alpha * p.tgc_compensation * self.depths).astype(np.float32)[:, None]
        self.coarse_rows = np.linspace(0, H - 1, 9)
        self.coarse_cols = np.linspace(0, W - 1, 9)
        self.noise_bank = tex_rng.standard_normal((2, 2 * H, 2 * W)).astype(np.float32)
        self.speckle_gain = np.float32(1.0)
        self.speckle_gain = np.float32(1.0 / self._speckle_rms(tex_rng))
        self.fields = phantom.fields()

    def _grid(self, lateral: np.ndarray) -> np.ndarray:
        grid = np.zeros((self.probe.rows, len(lateral), 3), dtype=np.float32)
        grid[..., 0] = lateral[None, :]
        grid[..., 1] = self.depths[:, None]
        return grid.reshape(-1, 3)

    def _kernels(self) -> None:
        p = self.probe
        to_sigma = 1.0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))
        sa = p.axial_fwhm_m * to_sigma / self.dy
        ya = np.arange(-math.ceil(4 * sa) - 1, math.ceil(4 * sa) + 2, dtype=np.float32)
        envelope = np.exp(-0.5 * (ya / sa) ** 2)
        period = max(3.0, 2.5 * sa)  # baseband carrier, kept below Nyquist on the pixel grid
        self.k_axial_cos = (envelope * np.cos(2 * np.pi * ya / period)).astype(np.float32)[:, None]
        self.k_axial_sin = (envelope * np.sin(2 * np.pi * ya / period)).astype(np.float32)[:, None]
        self.sigma_axial_px = sa
        self.k_lat, self.k_lat_tissue = [], []
        for fwhm in (p.lateral_fwhm_m, p.lateral_fwhm_far_m):
            for pixel, out in ((self.dx, self.k_lat), (self.dx * self.step, self.k_lat_tissue)):
                s = fwhm * to_sigma / pixel
                x = np.arange(-math.ceil(3 * s) - 1, math.ceil(3 * s) + 2, dtype=np.float32)
                k = np.exp(-0.5 * (x / s) ** 2)
                out.append((k / k.sum()).astype(np.float32)[:, None])
        w = np.clip(np.abs(self.depths - p.focus_depth_m) / p.depth_of_field_m, 0, 1)
        self.far_weight = w.astype(np.float32)[:, None]

    # --- public ------------------------------------------------------------------------------------
    def render(self, T_P_U: np.ndarray, poses: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(B-mode image uint8 HxW, bone-surface label uint8 HxW) for a probe pose in P."""
        frame = self.render_frame(T_P_U, poses)
        return frame.image, frame.label

    def render_R(self, T_R_U: np.ndarray, poses: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """The same for a probe pose in the robot base frame."""
        return self.render(inv(self.phantom.T_R_P) @ T_R_U, poses)

    def render_image(self, T_P_U: np.ndarray, poses: dict[str, np.ndarray]) -> np.ndarray:
        """The B-mode image alone, for what only shows it (the emulated machine at its frame rate)."""
        return self.render_frame(T_P_U, poses, with_label=False).image

    def render_frame(
        self, T_P_U: np.ndarray, poses: dict[str, np.ndarray], with_label: bool = True
    ) -> BModeFrame:
        if not is_rigid(T_P_U, tol=1e-5):
            raise ValueError(
                "T_P_U is not a rigid 4x4 transform (probe image frame U in the phantom frame P)"
            )
        self.phantom.check_poses(poses)
        p = self.probe
        H, W = p.rows, p.columns
        media = self._media(T_P_U, self.lateral)  # per-column ranges along depth
        coupled = media["coupled"]
        hit_row, hit_depth, hit_level, cos_inc, roughness = self._bone(T_P_U, poses, coupled, media)
        gain = _GainAt(self, media)  # only the echo pixels need it at full resolution
        i_part, q_part = self._tissue(T_P_U, poses, hit_depth)
        echoes = self._specular_lines(hit_depth, hit_level, cos_inc, roughness, gain, coupled)
        self._surface_echo(echoes, media, gain)
        spurious = self._spurious(echoes, hit_row, media, gain)
        i_part += self._lateral(echoes)
        r, c = self.rng.integers(0, H), self.rng.integers(0, W)
        noise_scale = self.tgc * np.float32(p.electronic_noise)
        i_part += self.noise_bank[0, r : r + H, c : c + W] * noise_scale
        q_part += self.noise_bank[1, r : r + H, c : c + W] * noise_scale
        envelope = cv2.magnitude(i_part, q_part)
        if not coupled.all():
            envelope[:, ~coupled] = self._ring_down(int((~coupled).sum()))
        image = self._log_compress(envelope)
        label = self._label(hit_depth, hit_level, cos_inc, coupled) if with_label else None
        return BModeFrame(
            image=image,
            label=label,
            bone_depth_m=hit_depth,
            bone_level=hit_level,
            incidence_cos=cos_inc,
            coupled=coupled,
            spurious_boxes=spurious,
        )

    # --- media along each scan line ------------------------------------------------------------------
    def _media(self, T_P_U: np.ndarray, lateral: np.ndarray) -> dict[str, np.ndarray]:
        """Depth ranges per line: gelatin [gel_in, gel_out), air from `air_from` on (beam leaves water).

        The block is a box in P with a (possibly crowned) top; the water above it is unbounded.
        """
        ph = self.phantom
        start = transform_points(T_P_U, np.stack([lateral, 0 * lateral, 0 * lateral], axis=1))
        beam = T_P_U[:3, 1]
        lo, hi = ph.block_min_P.copy(), ph.block_max_P
        gel_in = np.zeros(len(lateral))
        gel_out = np.full(len(lateral), np.inf)
        for _ in range(2):  # the top follows the crown at the entry point (exact for a flat top)
            entry = start + gel_in[:, None] * beam
            top = ph.surface_x(entry[:, 1], entry[:, 2])
            lows = np.stack([top, np.full_like(top, lo[1]), np.full_like(top, lo[2])], axis=1)
            gel_in, gel_out = np.zeros(len(lateral)), np.full(len(lateral), np.inf)
            for axis in range(3):
                if abs(beam[axis]) < 1e-12:
                    outside = (start[:, axis] < lows[:, axis]) | (start[:, axis] > hi[axis])
                    gel_out[outside] = -np.inf
                    continue
                t1 = (lows[:, axis] - start[:, axis]) / beam[axis]
                t2 = (hi[axis] - start[:, axis]) / beam[axis]
                gel_in = np.maximum(gel_in, np.minimum(t1, t2))
                gel_out = np.minimum(gel_out, np.maximum(t1, t2))
        empty = gel_out <= gel_in
        gel_in[empty], gel_out[empty] = np.inf, np.inf
        in_water = start[:, 0] >= ph.water_x_P
        in_gel = gel_in <= 1e-4  # a face within 0.1 mm of the gelatin couples through its gel film
        air_from = np.full(len(lateral), np.inf)
        if beam[0] < 0:  # pointing up out of the water
            air_from = np.maximum((ph.water_x_P - start[:, 0]) / beam[0], 0.0)
            air_from = np.where(in_gel, np.maximum(air_from, gel_out), air_from)
        return {
            "coupled": in_water | in_gel,
            "gel_in": gel_in.astype(np.float32),
            "gel_out": gel_out.astype(np.float32),
            "air_from": air_from.astype(np.float32),
        }

    def _gain(self, media: dict[str, np.ndarray]) -> np.ndarray:
        """Two-way attenuation through the gelatin on the way to each pixel, times the TGC."""
        path = np.clip(
            self.depths[:, None] - media["gel_in"][None, :],
            0.0,
            np.maximum(media["gel_out"] - media["gel_in"], 0.0)[None, :],
        )
        return np.exp(np.float32(-2.0 * self.alpha) * path) * self.tgc

    # --- bone --------------------------------------------------------------------------------------
    def _bone(self, T_P_U, poses, coupled, media):
        """First bone surface per column: row, sub-pixel depth, level, incidence cos, echo roughness.

        Bone is searched on every second row (0.5 mm thin parts at grazing angles may be missed), then
        the crossing is refined on the trilinear distance field to well under a pixel.
        """
        H, W = self.probe.rows, self.probe.columns
        first = np.full(W, H, dtype=np.int64)
        level_of = np.zeros(W, dtype=np.uint8)
        T_U_P = inv(T_P_U)
        grid = self.grid_U.reshape(H, W, 3)
        for k, (level, fld) in enumerate(self.fields.items(), start=1):
            corners_U = transform_points(T_U_P @ poses[level], fld.corners_m)
            if corners_U[:, 2].min() > 0 or corners_U[:, 2].max() < 0:
                continue
            c0 = max(int(np.floor(corners_U[:, 0].min() / self.dx)), 0)
            c1 = min(int(np.ceil(corners_U[:, 0].max() / self.dx)) + 1, W)
            r0 = max(int(np.floor(corners_U[:, 1].min() / self.dy)) // 2 * 2, 0)
            r1 = min(int(np.ceil(corners_U[:, 1].max() / self.dy)) + 2, H)
            if c1 <= c0 or r1 <= r0:
                continue
            block = grid[r0:r1:2, c0:c1].reshape(-1, 3)
            T_L_U = inv(poses[level]) @ T_P_U
            inside = fld.inside(_plane_to(T_L_U[:3, :3], T_L_U[:3, 3], block).T).reshape(-1, c1 - c0)
            rows = np.where(inside.any(axis=0), np.argmax(inside, axis=0) * 2 + r0, H)
            better = rows < first[c0:c1]
            first[c0:c1] = np.where(better, rows, first[c0:c1])
            level_of[c0:c1] = np.where(better, k, level_of[c0:c1])
        beyond = ~coupled | (first * self.dy >= media["air_from"])
        first[beyond], level_of[beyond] = H, 0
        depth = np.full(W, np.nan)
        cos_inc = np.zeros(W)
        rough = np.ones(W, dtype=np.float32)
        for k, (level, fld) in enumerate(self.fields.items(), start=1):
            cols = np.flatnonzero(level_of == k)
            if cols.size == 0:
                continue
            T_L_U = inv(poses[level]) @ T_P_U
            d_in = first[cols] * self.dy
            d_hit = self._refine(fld, T_L_U, self.lateral[cols], np.maximum(d_in - 2 * self.dy, 0.0), d_in)
            depth[cols] = d_hit
            at = transform_points(T_L_U, np.stack([self.lateral[cols], d_hit, 0 * d_hit], axis=1))
            normal_U = fld.gradient(at) @ T_L_U[:3, :3]  # rotate Lk normals into U
            cos_inc[cols] = np.clip(-normal_U[:, 1], 0.0, 1.0)
            rough[cols] = np.abs(self._scatterers((at @ self.R_tex.T).T))
        first = np.where(np.isfinite(depth), np.ceil(np.nan_to_num(depth) / self.dy), H).astype(np.int64)
        return first, depth, level_of, cos_inc, rough

    @staticmethod
    def _refine(fld, T_L_U: np.ndarray, x_U: np.ndarray, d_out: np.ndarray, d_in: np.ndarray) -> np.ndarray:
        """Sub-pixel depth of the surface between an outside and an inside sample (regula falsi)."""

        def sdf_at(d):
            return fld.sample_linear(transform_points(T_L_U, np.stack([x_U, d, 0 * d], axis=1)))

        s_out, s_in = sdf_at(d_out), sdf_at(d_in)
        step = d_in - d_out
        for _ in range(3):  # the nearest-voxel test can flag a point just outside: step on past it
            late = s_in > 0
            if not late.any():
                break
            d_out, s_out = np.where(late, d_in, d_out), np.where(late, s_in, s_out)
            d_in = np.where(late, d_in + step, d_in)
            s_in = np.where(late, sdf_at(d_in), s_in)
        for _ in range(3):  # and the sample before can be just inside: step back before it
            early = s_out <= 0
            if not early.any():
                break
            d_in, s_in = np.where(early, d_out, d_in), np.where(early, s_out, s_in)
            d_out = np.where(early, np.maximum(d_out - step, 0.0), d_out)
            s_out = np.where(early, sdf_at(d_out), s_out)
        for _ in range(3):
            s_out_c = np.where(s_out > 0, s_out, 0.0)
            denom = np.where(s_out_c - s_in > 1e-12, s_out_c - s_in, 1.0)
            d_mid = np.clip(d_out + (d_in - d_out) * s_out_c / denom, d_out, d_in)
            s_mid = sdf_at(d_mid)
            outside = s_mid > 0
            d_out, s_out = np.where(outside, d_mid, d_out), np.where(outside, s_mid, s_out)
            d_in, s_in = np.where(outside, d_in, d_mid), np.where(outside, s_in, s_mid)
        denom = np.where(s_out - s_in > 1e-12, s_out - s_in, 1.0)
        return np.where(s_out - s_in > 1e-12, d_out + (d_in - d_out) * np.maximum(s_out, 0) / denom, d_in)

    def _specular_lines(self, depth, level, cos_inc, roughness, gain, coupled) -> np.ndarray:
        """The bone echo: a pulse at the surface with a short tail into the bone, sub-pixel placed."""
        p = self.probe
        H, W = p.rows, p.columns
        out = np.zeros((H, W), dtype=np.float32)
        cols = np.flatnonzero(np.isfinite(depth) & coupled)
        if cols.size == 0:
            return out
        amplitude = p.bone_specular * cos_inc[cols] ** p.specular_exponent + p.bone_diffuse * cos_inc[cols]
        amplitude *= (1.0 - p.bone_roughness) + p.bone_roughness * np.minimum(roughness[cols], 2.5) / 0.8
        centre = depth[cols] / self.dy
        r_hit = np.clip(np.floor(centre).astype(int), 0, H - 1)
        amplitude *= gain[r_hit, cols]
        tail_px = p.bone_tail_m / self.dy
        offsets = np.arange(-int(4 * self.sigma_axial_px) - 2, int(4 * tail_px) + 3)
        rows = r_hit[None, :] + offsets[:, None]
        u = rows - centre[None, :]
        profile = np.exp(-0.5 * (u / self.sigma_axial_px) ** 2)
        profile = np.where(
            u > 0, np.maximum(profile, 0.6 * np.exp(-u / tail_px) * (u < 4 * tail_px)), profile
        )
        valid = (rows >= 0) & (rows < H)
        cc = np.broadcast_to(cols[None, :], rows.shape)
        out[rows[valid], cc[valid]] = (profile * amplitude[None, :])[valid].astype(np.float32)
        return out

    def _surface_echo(self, echoes: np.ndarray, media: dict[str, np.ndarray], gain: np.ndarray) -> None:
        """A faint line where the beam enters the gelatin from the water above it."""
        entry = media["gel_in"]
        cols = np.flatnonzero(media["coupled"] & np.isfinite(entry) & (entry > self.dy))
        rows = np.rint(entry[cols] / self.dy).astype(int)
        keep = rows < self.probe.rows
        echoes[rows[keep], cols[keep]] += self.probe.interface_echo * gain[rows[keep], cols[keep]]

    # --- tissue and image formation ------------------------------------------------------------------
    def _tissue(self, T_P_U, poses, hit_depth) -> tuple[np.ndarray, np.ndarray]:
        """Speckle (I, Q) of the soft tissue at full size, formed on the tissue lines and resized."""
        p = self.probe
        H, W = p.rows, p.columns
        media = self._media(T_P_U, self.tissue_lateral)
        gain = self._gain(media)
        depth = self.depths[:, None]
        gel = (depth >= media["gel_in"][None, :]) & (depth < media["gel_out"][None, :])
        lit = media["coupled"][None, :] & (depth < media["air_from"][None, :])
        full = np.arange(len(self.tissue_lateral)) * self.step + (self.step - 1) // 2
        bone = np.nan_to_num(hit_depth[full], nan=np.inf).astype(np.float32)[None, :]
        reflect = np.where(gel, np.float32(p.tissue_echo), np.float32(p.water_echo)) * lit
        reflect = reflect * np.where(depth >= bone, np.float32(p.bone_transmission), np.float32(1.0)) * gain
        active = reflect > 1e-6
        scatter = np.zeros(reflect.shape, dtype=np.float32)
        if active.any():
            # texture coordinates of the tissue's rest position, R_tex (T_P_U p_U + shift), on the
            # whole tissue grid: an outer sum is cheaper than gathering the active points first
            A = (self.R_tex @ T_P_U[:3, :3]).astype(np.float32)
            b = (self.R_tex @ T_P_U[:3, 3]).astype(np.float32)
            x, y = self.tissue_lateral.astype(np.float32)[None, :], self.depths[:, None]
            coords = self._tissue_shift(T_P_U, poses)
            for k in range(3):
                coords[k] += A[k, 0] * x + A[k, 1] * y + b[k]
            scatter = np.where(active, self._scatterers(coords.reshape(3, -1)).reshape(active.shape), scatter)
        field_rf = scatter * (reflect * self.speckle_gain)
        near, far = self.k_lat_tissue
        out = []
        for k_ax in (self.k_axial_cos, self.k_axial_sin):
            a = cv2.sepFilter2D(field_rf, cv2.CV_32F, near, k_ax, borderType=cv2.BORDER_CONSTANT)
            b = cv2.sepFilter2D(field_rf, cv2.CV_32F, far, k_ax, borderType=cv2.BORDER_CONSTANT)
            blended = a + self.far_weight * (b - a)
            out.append(
                cv2.resize(blended, (W, H), interpolation=cv2.INTER_LINEAR) if self.step > 1 else blended
            )
        return out[0], out[1]

    def _scatterers(self, coords: np.ndarray) -> np.ndarray:
        """The periodic scatterer texture, trilinear at (3, N) texture coordinates.

        What `ndimage.map_coordinates(texture, coords, order=1, mode="grid-wrap")` gives (to 1e-6),
        written out because scipy's generic spline loop took 4 ms of the frame's 15 for the 33k
        tissue points. The texture is padded by one wrapped voxel in x and y and stored as (voxel,
        its +z neighbour) pairs, so the 8 corners are 4 `take`s at fixed offsets from the cell's
        index (0.74 ms for 33k points against 1.3 with 8 single `take`s; scipy's ~5x slower still).
        """
        n = self.texture.shape[0]  # a power of two: the wrap is a bit mask
        pairs = self._texture_z_pairs
        stride_y = pairs.shape[2]
        stride_x = pairs.shape[1] * stride_y
        cell = np.floor(coords)
        t = (coords - cell).astype(np.float32)
        i = cell.astype(np.int32) & (n - 1)
        base = i[0] * stride_x + i[1] * stride_y + i[2]
        flat = pairs.ravel()
        tx, ty, tz = t
        lines = []
        for offset in (0, stride_y, stride_x, stride_x + stride_y):  # 4 lines along z, blended in z
            pair = flat.take(base + offset)
            v = pair.real
            lines.append(v + (pair.imag - v) * tz)
        v0 = lines[0] + (lines[1] - lines[0]) * ty
        v1 = lines[2] + (lines[3] - lines[2]) * ty
        return v0 + (v1 - v0) * tx

    def _speckle_rms(self, rng: np.random.Generator) -> float:
        """RMS envelope of unit-reflectivity tissue, so that `tissue_echo` is the speckle's RMS amplitude."""
        H, Wt = self.probe.rows, len(self.tissue_lateral)
        R = Rotation.from_rotvec(rng.normal(0, 1, 3)).as_matrix()
        points = self.tissue_U @ R.T + rng.uniform(0, 0.05, 3)
        field_rf = self._scatterers((points @ self.R_tex.T).T).reshape(H, Wt).astype(np.float32)
        near = self.k_lat_tissue[0]
        i = cv2.sepFilter2D(field_rf, cv2.CV_32F, near, self.k_axial_cos, borderType=cv2.BORDER_REFLECT)
        q = cv2.sepFilter2D(field_rf, cv2.CV_32F, near, self.k_axial_sin, borderType=cv2.BORDER_REFLECT)
        return float(np.sqrt(np.mean(i * i + q * q)))

    def _tissue_shift(self, T_P_U, poses) -> np.ndarray:
        """(3, H, Wt) rest minus current tissue position on the tissue grid, in texture units (coarse 9x9)."""
        H, Wt = self.probe.rows, len(self.tissue_lateral)
        rr, cc = np.meshgrid(self.coarse_rows, self.coarse_cols, indexing="ij")
        coarse_U = np.stack([cc.ravel() * self.dx, rr.ravel() * self.dy, 0 * rr.ravel()], axis=1)
        coarse_P = transform_points(T_P_U, coarse_U)
        shift = (self.phantom.tissue_rest_points(coarse_P, poses) - coarse_P) @ self.R_tex.T  # texture units
        shift = shift.astype(np.float32)
        shift = cv2.resize(
            shift.reshape(len(self.coarse_rows), len(self.coarse_cols), 3),
            (Wt, H),
            interpolation=cv2.INTER_LINEAR,
        )
        return np.ascontiguousarray(np.moveaxis(shift, 2, 0))

    def _lateral(self, image: np.ndarray) -> np.ndarray:
        """Lateral PSF of the bone echoes (unit-sum kernels: a long flat echo keeps its amplitude)."""
        near, far = self.k_lat
        one = np.ones((1, 1), dtype=np.float32)
        a = cv2.sepFilter2D(image, cv2.CV_32F, near, one, borderType=cv2.BORDER_CONSTANT)
        b = cv2.sepFilter2D(image, cv2.CV_32F, far, one, borderType=cv2.BORDER_CONSTANT)
        return a + self.far_weight * (b - a)

    def _ring_down(self, columns: int) -> np.ndarray:
        """What an element in air shows: reverberation in the lens near the top, then noise."""
        H = self.probe.rows
        depth = self.depths[:, None].astype(float)
        lens = 0.9e-3
        bands = sum(
            0.25 * 0.55**n * np.exp(-0.5 * ((depth - n * lens) / (0.25e-3)) ** 2) for n in range(1, 7)
        )
        noise = np.abs(self.rng.standard_normal((H, columns))) * self.probe.electronic_noise * self.tgc
        return (bands + noise).astype(np.float32)

    def _log_compress(self, envelope: np.ndarray) -> np.ndarray:
        """8-bit display of the envelope: 20 log10 over `dynamic_range_db`, shifted by `gain_db`.

        One ln and one scale-and-offset, with OpenCV's SIMD ln (with render_frame's cv2.magnitude for
        the envelope, 0.14 against numpy's 0.72 ms a frame): on 96 test frames 36 of 6.3 M pixels came
        out one grey level apart.
        """
        p = self.probe
        scale = 255.0 / p.dynamic_range_db
        ln = cv2.log(np.maximum(envelope, np.float32(1e-6)))
        db_per_ln = 20.0 / math.log(10.0)
        scaled = ln * np.float32(db_per_ln * scale) + np.float32((p.dynamic_range_db + p.gain_db) * scale)
        return np.clip(scaled, 0, 255).astype(np.uint8)

    def _label(self, depth, level, cos_inc, coupled) -> np.ndarray:
        p = self.probe
        H, W = p.rows, p.columns
        label = np.zeros((H, W), dtype=np.uint8)
        cols = np.flatnonzero(np.isfinite(depth) & coupled & (cos_inc >= p.visibility_cos))
        if cols.size == 0:
            return label
        top = np.clip(np.rint(depth[cols] / self.dy).astype(int), 0, H - 1)
        bottom = np.clip(np.rint((depth[cols] + p.label_thickness_m) / self.dy).astype(int), 0, H - 1)
        rows = np.arange(H)[:, None]
        mask = (rows >= top[None, :]) & (rows <= bottom[None, :])
        label[:, cols] = np.where(mask, level[cols][None, :], 0).astype(np.uint8)
        return label

    def _spurious(
        self, echoes: np.ndarray, hit_row: np.ndarray, media: dict[str, np.ndarray], gain: np.ndarray
    ) -> list[tuple[int, int, int, int]]:
        """Spurious bright structures (bubbles, gel cracks) in a fraction of frames; never labelled."""
        p = self.probe
        if p.spurious_echo_frame_fraction <= 0 or self.rng.random() >= p.spurious_echo_frame_fraction:
            return []
        H, W = echoes.shape
        top = np.ceil(np.minimum(media["gel_in"], H * self.dy) / self.dy).astype(int) + 4
        bottom = np.minimum(hit_row, H) - 8
        cols_ok = np.flatnonzero(media["coupled"] & (bottom > top))
        boxes: list[tuple[int, int, int, int]] = []
        if cols_ok.size == 0:
            return boxes
        for _ in range(int(self.rng.integers(1, 4))):
            c = int(self.rng.choice(cols_ok))
            r = int(self.rng.integers(top[c], bottom[c]))
            length = max(int(self.rng.uniform(2e-3, 8e-3) / self.dx), 2)
            slope = math.tan(self.rng.uniform(-0.35, 0.35)) * self.dx / self.dy
            cols = np.arange(c, min(c + length, W))
            rows = np.clip(np.rint(r + (cols - c) * slope).astype(int), 0, H - 1)
            amplitude = self.rng.uniform(0.3, 0.8) * np.sin(np.linspace(0.2, np.pi - 0.2, len(cols))) ** 0.5
            echoes[rows, cols] += (amplitude * gain[rows, cols]).astype(np.float32)
            boxes.append((int(rows.min()), int(cols.min()), int(rows.max()), int(cols.max())))
        return boxes
