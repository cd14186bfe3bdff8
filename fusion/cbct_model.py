"""CBCT volume -> the neutral spine model: one surface mesh and local frame per vertebra, in C.

Steps (the paper did them in 3D Slicer): read the volume (NIfTI through nibabel, NRRD through pynrrd,
DICOM through pydicom when installed) with its world frame as C (RAS, metres); threshold bone (Otsu
on the non-air voxels unless a threshold is given); fill each bone's interior (a cortical shell
around darker trabecular bone); separate the vertebrae by connected components and split any
component that spans several vertebrae at the thinnest cross-section along the spine axis (discs
are where neighbours touch least), or take a label map instead; extract each surface by marching
cubes on the intensities (partial volume places it between voxels), smooth (Taubin, which does not
shrink) and decimate (quadric); give each its frame (`spine_model.local_frame`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from pydantic import BaseModel, ConfigDict, Field
from scipy import ndimage

from spinemotion.errors import ConfigError

from .spine_model import SpineModel, model_from_meshes_C

_RAS_FROM = {
    "right": 1.0,
    "left": -1.0,
    "anterior": 1.0,
    "posterior": -1.0,
    "superior": 1.0,
    "inferior": -1.0,
}


class CbctModelParams(BaseModel):
    model_config = ConfigDict(extra="forbid")

    threshold_hu: float | None = None  # None: Otsu over the voxels above air
    surface_hu: float | None = None  # None: half way from soft tissue to cortical bone
    min_volume_m3: float = Field(2e-6, gt=0)  # smaller bone pieces are noise (2 cm^3)
    level_names: list[str] | None = None  # top to bottom; default L1... counted up to L5
    expected_levels: int | None = Field(None, ge=3)
    smoothing_iterations: int = Field(10, ge=0)
    target_faces: int = Field(20000, ge=500)


def read_volume(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(voxel data, affine from voxel index to RAS millimetres) of a NIfTI, NRRD or DICOM volume.

    The file's own length unit (NIfTI xyzt_units, NRRD space units) is converted to mm; ConfigError
    for a volume that is not 3D, too large, non-finite, or whose voxel size is no CBCT's in mm.
    """
    path = Path(path)
    name = path.name.lower()
    if not path.exists():
        raise ConfigError(f"volume {path} does not exist")
    if path.is_dir():
        return _checked(path, *_read_dicom(path))
    if name.endswith((".nii", ".nii.gz")):
        return _checked(path, *_read_nifti(path))
    if name.endswith((".nrrd", ".nhdr")):
        return _checked(path, *_read_nrrd(path))
    raise ConfigError(
        f"{path}: unknown volume format (expected .nii, .nii.gz, .nrrd, .nhdr or a DICOM folder)"
    )


MAX_VOXELS = 1 << 29            # 512^3 is a large CBCT; 8x that is no volume this pipeline reads
VOXEL_MM_RANGE = (0.01, 20.0)   # CBCT voxels are 0.1-2 mm; outside this the length unit is wrong
_MM_PER_UNIT = {"mm": 1.0, "millimeter": 1.0, "millimeters": 1.0, "millimetre": 1.0, "m": 1e3, "meter": 1e3,
                "meters": 1e3, "metre": 1e3, "um": 1e-3, "micron": 1e-3, "microns": 1e-3, "unknown": 1.0}


def _check_size(path: Path, shape: tuple[int, ...]) -> None:
    if len(shape) != 3 and not (len(shape) == 4 and shape[3] == 1):
        raise ConfigError(f"{path}: volume of shape {tuple(shape)} is not 3D")
    if not 0 < int(np.prod(shape, dtype=np.int64)) <= MAX_VOXELS:
        raise ConfigError(f"{path}: volume of shape {tuple(shape)} has no voxels or more than {MAX_VOXELS}")


def _checked(path: Path, data: np.ndarray, affine: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The volume as read, once it is 3D, finite and in mm (a NaN voxel or a metre affine would
    otherwise pass silently into the segmentation)."""
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    _check_size(path, data.shape)
    if not np.issubdtype(data.dtype, np.integer) and not np.issubdtype(data.dtype, np.floating):
        raise ConfigError(f"{path}: voxels of type {data.dtype} are not intensities")
    if np.issubdtype(data.dtype, np.floating) and not np.isfinite(data).all():
        raise ConfigError(f"{path}: volume has {int((~np.isfinite(data)).sum())} non-finite voxels")
    if affine.shape != (4, 4) or not np.isfinite(affine).all() or abs(np.linalg.det(affine[:3, :3])) == 0:
        raise ConfigError(f"{path}: voxel-to-world affine is not finite and invertible: {affine.tolist()}")
    spacing_mm = np.linalg.norm(affine[:3, :3], axis=0)
    low, high = VOXEL_MM_RANGE
    if not np.all((spacing_mm >= low) & (spacing_mm <= high)):
        raise ConfigError(f"{path}: voxel spacing {spacing_mm.round(6).tolist()} mm is outside "
                          f"{low}-{high} mm (metres, or no length unit in the file?)")
    return data, affine


def _read_nifti(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import nibabel as nib

    try:
        image = nib.load(str(path))
        _check_size(path, image.shape)
        unit = image.header.get_xyzt_units()[0]
        if unit not in _MM_PER_UNIT:
            raise ConfigError(f"{path}: NIfTI length unit {unit!r} is not one of {sorted(_MM_PER_UNIT)}")
        affine = np.asarray(image.affine, dtype=float)
        affine[:3] *= _MM_PER_UNIT[unit]
        return np.asanyarray(image.dataobj), affine
    except ConfigError:
        raise
    except Exception as err:  # nibabel raises its own ImageFileError, OSError, ValueError ...
        raise ConfigError(f"{path}: cannot read NIfTI: {err}") from err


def _read_nrrd(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import nrrd

    try:
        header = nrrd.read_header(str(path))
        _check_size(path, tuple(int(n) for n in header["sizes"]))
        data, header = nrrd.read(str(path))
        directions = np.asarray(header["space directions"], dtype=float)
        origin = np.asarray(header["space origin"], dtype=float)
        space = str(header.get("space", "right-anterior-superior")).lower()
        units = [str(u).lower() for u in header.get("space units", ["mm"] * 3)]
    except ConfigError:
        raise
    except Exception as err:  # pynrrd raises NRRDError, KeyError, ValueError
        raise ConfigError(f"{path}: cannot read NRRD with space directions and origin: {err}") from err
    if directions.shape != (3, 3) or origin.shape != (3,):
        raise ConfigError(f"{path}: NRRD space directions {directions.shape} and origin {origin.shape} "
                          "are not those of a 3D volume")
    if len(units) != 3 or len({_MM_PER_UNIT.get(u) for u in units}) != 1 or units[0] not in _MM_PER_UNIT:
        raise ConfigError(f"{path}: NRRD space units {units} are not one length unit "
                          f"of {sorted(_MM_PER_UNIT)}")
    directions, origin = directions * _MM_PER_UNIT[units[0]], origin * _MM_PER_UNIT[units[0]]
    aliases = {
        "ras": "right-anterior-superior",
        "lps": "left-posterior-superior",
        "las": "left-anterior-superior",
    }
    words = aliases.get(space, space).split("-")
    if len(words) != 3 or any(w not in _RAS_FROM for w in words):
        raise ConfigError(
            f"{path}: NRRD space {space!r} is not an anatomical space like right-anterior-superior"
        )
    to_ras = np.diag([_RAS_FROM[w] for w in words])
    affine = np.eye(4)
    affine[:3, :3] = to_ras @ directions.T
    affine[:3, 3] = to_ras @ origin
    return data, affine


def _read_dicom(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    try:
        import pydicom
    except ImportError as err:
        raise ConfigError(
            f"{folder}: reading DICOM needs pydicom (pip install pydicom), or convert the "
            "series to NIfTI first (dcm2niix)"
        ) from err
    slices = []
    for file in sorted(folder.iterdir()):
        try:
            ds = pydicom.dcmread(str(file))
            slices.append((ds, np.asarray(ds.ImagePositionPatient, dtype=float)))
        except Exception:  # not every file in a folder is an image slice
            continue
    if len(slices) < 2:
        raise ConfigError(f"{folder}: fewer than two DICOM image slices")
    ds0 = slices[0][0]
    row, col = (
        np.asarray(ds0.ImageOrientationPatient[:3], float),
        np.asarray(ds0.ImageOrientationPatient[3:], float),
    )
    normal = np.cross(row, col)
    slices.sort(key=lambda item: float(item[1] @ normal))
    spacing = np.asarray(ds0.PixelSpacing, dtype=float)
    step = slices[1][1] - slices[0][1]
    data = np.stack(
        [
            s.pixel_array * float(getattr(s, "RescaleSlope", 1)) + float(getattr(s, "RescaleIntercept", 0))
            for s, _ in slices
        ],
        axis=-1,
    ).transpose(1, 0, 2)  # (column, row, slice)
    affine_lps = np.eye(4)
    affine_lps[:3, 0], affine_lps[:3, 1], affine_lps[:3, 2] = row * spacing[1], col * spacing[0], step
    affine_lps[:3, 3] = slices[0][1]
    return data, np.diag([-1.0, -1.0, 1.0, 1.0]) @ affine_lps


def otsu_threshold(data: np.ndarray) -> float:
    """Otsu's threshold over the voxels above air (skimage), so air does not take one of the classes."""
    from skimage.filters import threshold_otsu

    values = data[data > -500].astype(np.float32)
    if values.size < 100:
        raise ConfigError("volume has almost no voxels above air; cannot find a bone threshold")
    return float(threshold_otsu(values))


def surface_level(data: np.ndarray, bone: np.ndarray, threshold: float) -> float:
    """Iso-level of the bone surface: halfway between soft tissue and cortical bone.

    A blurred edge crosses its half height where the true surface is; the segmentation threshold
    (Otsu) sits lower, between soft tissue and the mix of cortical and trabecular bone, and would put
    the surface outside. Soft tissue is the median of the non-bone voxels above air, cortical bone
    the 90th percentile of the bone voxels.
    """
    soft = data[(~bone) & (data > -500) & (data < threshold)]
    if soft.size < 100 or not bone.any():
        return threshold
    return float(0.5 * (np.median(soft) + np.percentile(data[bone], 90)))


def _superior_index(affine: np.ndarray) -> tuple[int, float]:
    """The voxel axis most aligned with RAS superior, and its sign."""
    axis = int(np.argmax(np.abs(affine[2, :3])))
    return axis, float(np.sign(affine[2, axis]))


def separate_vertebrae(bone: np.ndarray, affine: np.ndarray, params: CbctModelParams) -> np.ndarray:
    """Label image of the vertebrae, 1 = the top one.

    Neighbours touch (facet joints, blur), and their processes overlap along the spine axis, so no
    plane separates them. The vertebral bodies do separate: they are the thickest bone, with a disc
    between each pair, so the cores where the distance to the background exceeds a level t are the
    bodies once t is large enough. t rises until there are as many cores as vertebrae (or, with no
    count given, as many as the most it ever finds); a watershed of the distance map seeded from the
    cores then gives every bone voxel to its vertebra, with boundaries along the narrowest bridges.
    """
    from skimage.segmentation import watershed

    spacing_mm = np.sqrt((affine[:3, :3] ** 2).sum(axis=0))
    voxel_m3 = float(np.prod(spacing_mm)) * 1e-9
    solid = ndimage.binary_fill_holes(bone)
    pieces, count = ndimage.label(solid)
    sizes = ndimage.sum_labels(np.ones_like(pieces), pieces, index=np.arange(1, count + 1))
    keep = np.isin(pieces, 1 + np.flatnonzero(sizes * voxel_m3 >= params.min_volume_m3))
    if not keep.any():
        raise ConfigError("no bone piece large enough for a vertebra; check the threshold")
    distance = ndimage.distance_transform_edt(keep, sampling=spacing_mm)
    axis, sign = _superior_index(affine)
    cores = _body_cores(distance, voxel_m3, params, axis)
    regions = watershed(-distance, cores, mask=keep)
    ids = [i for i in np.unique(regions) if i > 0]
    heights = [c[axis] for c in ndimage.center_of_mass(regions > 0, regions, index=ids)]
    rank_of = np.zeros(int(regions.max()) + 1, dtype=np.uint8)
    rank_of[np.array(ids)[np.argsort(-sign * np.asarray(heights))]] = np.arange(1, len(ids) + 1)
    return rank_of[regions]  # one pass over the volume instead of one per vertebra


def _stacked(labels: np.ndarray, candidates: np.ndarray, sizes: np.ndarray, axis: int) -> np.ndarray:
    """The candidate cores that stack along the spine axis, as vertebral bodies do.

    Largest first, a core is kept unless most of its extent along the axis lies within the kept
    ones': a fragment beside a body (a pedicle, a waist of a thin body at a low t) is at the height
    of that body, a body of its own is not. Without this a 1 mm scan's first t with five cores had
    L1 in two pieces and L4 and L5 still one, so every label below L1 was a level off.
    """
    slices = ndimage.find_objects(labels)
    kept: list[tuple[int, int]] = []
    out = []
    for i in candidates[np.argsort(-sizes[candidates - 1])]:
        low, high = slices[i - 1][axis].start, slices[i - 1][axis].stop
        covered = np.zeros(high - low, dtype=bool)
        for a, b in kept:
            covered[max(a, low) - low : max(min(b, high) - low, 0)] = True
        if covered.mean() <= 0.5:
            kept.append((low, high))
            out.append(i)
    return np.asarray(out, dtype=int)


def _body_cores(distance: np.ndarray, voxel_m3: float, params: CbctModelParams, axis: int = 2) -> np.ndarray:
    """Markers of the vertebral bodies: components of distance > t for a level t (mm) that stack
    along the spine axis (`_stacked`).

    With a known count, the first t that yields that many cores (the largest ones). Without, the
    count that persists over the widest range of t (bodies stay separate over a long range; process
    fragments come and go), and the cores at the middle of that range.
    """
    min_core = 0.05 * params.min_volume_m3 / voxel_m3
    found: list[tuple[int, np.ndarray]] = []
    for t in np.arange(1.0, 20.0, 0.5):  # bounded: 38 levels
        labels, count = ndimage.label(distance > t)
        if count == 0:
            break
        sizes = ndimage.sum_labels(np.ones_like(labels), labels, index=np.arange(1, count + 1))
        big = _stacked(labels, 1 + np.flatnonzero(sizes >= min_core), sizes, axis)
        if params.expected_levels is not None and len(big) >= params.expected_levels:
            big = big[np.argsort(-sizes[big - 1])][: params.expected_levels]
            return np.where(np.isin(labels, big), labels, 0)
        found.append((len(big), np.where(np.isin(labels, big), labels, 0)))
    runs = [(n, i) for i, (n, _) in enumerate(found) if n >= 3]
    if params.expected_levels is not None or not runs:
        best = max((n for n, _ in found), default=0)
        raise ConfigError(
            f"could separate only {best} vertebrae"
            + (f", expected {params.expected_levels}" if params.expected_levels else "")
            + "; give a label map (--labels) or check the threshold"
        )
    best_len, best_mid, start = 0, 0, 0
    for i in range(1, len(found) + 1):
        if i == len(found) or found[i][0] != found[start][0]:
            if found[start][0] >= 3 and i - start > best_len:
                best_len, best_mid = i - start, (start + i - 1) // 2
            start = i
    return found[best_mid][1]


def surface(
    data: np.ndarray, region: np.ndarray, threshold: float, affine: np.ndarray, params: CbctModelParams
) -> trimesh.Trimesh:
    """The outer bone surface of one vertebra in C (metres): marching cubes at the threshold.

    The filled interior is forced above the threshold so the darker trabecular core adds no inner
    surface; outside the vertebra's own region everything is forced below, so neighbours stay out.
    """
    from skimage.measure import marching_cubes

    # Work in the vertebra's own box (a few voxels beyond the dilation below): the same result as on
    # the whole volume, at a fraction of its morphology's cost.
    found = ndimage.find_objects(region.astype(np.uint8))
    if not found:
        raise ConfigError("a vertebra's region is empty")
    box = tuple(slice(max(s.start - 5, 0), min(s.stop + 5, n))
                for s, n in zip(found[0], region.shape, strict=True))
    solid = ndimage.binary_fill_holes(region[box])
    near = ndimage.binary_dilation(solid, iterations=2)
    field = np.where(near, data[box].astype(np.float32), np.float32(threshold - 1000.0))
    field[ndimage.binary_erosion(solid, iterations=1)] = np.float32(threshold + 1000.0)
    sub = np.pad(field, 1, constant_values=threshold - 1000.0)
    verts, faces, _, _ = marching_cubes(sub, level=threshold)
    verts += np.array([b.start for b in box]) - 1.0
    # skimage winds its triangles inward (its returned normals point out, the faces' do not), and a
    # mirroring affine (an LPS index order) turns them again; fix_normals below repairs an inverted
    # mesh only when it is watertight, which the decimated surfaces often are not, so orient here
    if np.linalg.det(affine[:3, :3]) > 0:
        faces = faces[:, ::-1]
    mesh = trimesh.Trimesh(verts @ affine[:3, :3].T * 1e-3 + affine[:3, 3] * 1e-3, faces, process=True)
    pieces = mesh.split(only_watertight=False)
    if len(pieces) > 1:
        mesh = max(pieces, key=lambda m: len(m.faces))
    if params.smoothing_iterations:
        trimesh.smoothing.filter_taubin(mesh, iterations=params.smoothing_iterations)
    if len(mesh.faces) > params.target_faces:
        mesh = mesh.simplify_quadric_decimation(face_count=params.target_faces)
    trimesh.repair.fix_normals(mesh)
    if mesh.volume < 0:  # the signed volume of a nearly closed surface still says which way it faces
        mesh.invert()
    return mesh


def default_level_names(count: int) -> list[str]:
    """L1... for up to five vertebrae counted from the bottom at L5; more get T12, T11, ... above."""
    names = [f"L{5 - i}" for i in range(min(count, 5))][::-1]
    extra = [f"T{12 - i}" for i in range(count - len(names))][::-1]
    return extra + names


def extract_model(
    volume_path: str | Path, labels_path: str | Path | None = None, params: CbctModelParams | None = None
) -> tuple[SpineModel, dict]:
    """The spine model of a CBCT volume, and a report of what was found."""
    params = params or CbctModelParams()
    data, affine = read_volume(volume_path)
    data = np.asarray(data, dtype=np.float32)
    threshold = params.threshold_hu if params.threshold_hu is not None else otsu_threshold(data)
    if labels_path is not None:
        labels_raw, label_affine = read_volume(labels_path)
        if labels_raw.shape != data.shape or not np.allclose(label_affine, affine, atol=1e-3):
            raise ConfigError(f"{labels_path}: label map does not match the volume's grid")
        labels = _order_labels(np.asarray(labels_raw).astype(np.int32), affine)
    else:
        bone = ndimage.binary_opening(data > threshold, iterations=1)
        if params.expected_levels is None and params.level_names:
            params = params.model_copy(update={"expected_levels": len(params.level_names)})
        labels = separate_vertebrae(bone, affine, params)
    count = int(labels.max())
    names = params.level_names or default_level_names(count)
    if len(names) != count:
        raise ConfigError(f"found {count} vertebrae but {len(names)} level names were given: {names}")
    level = surface_level(data, labels > 0, threshold) if params.surface_hu is None else params.surface_hu
    meshes = {
        name: surface(data, labels == k, level, affine, params) for k, name in enumerate(names, start=1)
    }
    model = model_from_meshes_C(meshes, np.array([0.0, 1.0, 0.0]), source=str(volume_path))
    report = {
        "threshold_hu": threshold,
        "surface_hu": level,
        "vertebrae": count,
        "levels": names,
        "labels_from": "label map" if labels_path is not None else "threshold + components + splitting",
        "faces": {k: len(m.faces) for k, m in meshes.items()},
    }
    return model, report


def _order_labels(labels: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """Relabels any label ids (TotalSegmentator's, say) as 1 = top ... n = bottom."""
    axis, sign = _superior_index(affine)
    ids = [i for i in np.unique(labels) if i > 0]
    if len(ids) < 3:
        raise ConfigError(f"label map has {len(ids)} labels; a spine model needs three or more")
    heights = {i: np.nonzero(labels == i)[axis].mean() for i in ids}
    out = np.zeros(labels.shape, dtype=np.uint8)
    for rank, i in enumerate(sorted(ids, key=lambda i: -sign * heights[i]), start=1):
        out[labels == i] = rank
    return out
