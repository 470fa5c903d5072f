"""Independent reader check of a job's DICOM results (pydicom + nibabel).

Usage: dicom_results_check.py OUT_DIR

Reads every `*.dcm` of a job's output directory with pydicom (pixel data
decoded for the images) and compares:
- deformable_registration.dcm: `M_pre @ x + D(x)` at every grid node with
  `x + d(x)` from displacement.nii.gz (nibabel; RAS affine turned to LPS);
- spect_on_cta.dcm: `pixel * slope + intercept`, each frame placed by its
  Detector Information Sequence geometry, with spect_on_cta.nii.gz;
- registration.dcm: the matrix of the SPECT item (printed for the caller's
  point oracle).
Prints one JSON object.
"""

import json
import pathlib
import sys

import nibabel as nib
import numpy as np
import pydicom

LPS_FROM_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


def nifti_lps(path):
    img = nib.load(str(path))
    return np.asarray(img.dataobj), LPS_FROM_RAS @ img.affine


def check_dsr(ds, out):
    item = ds.DeformableRegistrationSequence[0]
    pre = np.array(
        item.PreDeformationMatrixRegistrationSequence[0].FrameOfReferenceTransformationMatrix,
        dtype=float,
    ).reshape(4, 4)
    grid = item.DeformableRegistrationGridSequence[0]
    assert [float(v) for v in grid.ImageOrientationPatient] == [1, 0, 0, 0, 1, 0]
    nx, ny, nz = (int(v) for v in grid.GridDimensions)
    res = np.array(grid.GridResolution, dtype=float)
    ipp = np.array(grid.ImagePositionPatient, dtype=float)
    vec = np.frombuffer(grid.VectorGridData, dtype="<f4").reshape(nz, ny, nx, 3)
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    x = ipp + np.stack([i, j, k], axis=-1) * res
    target = x @ pre[:3, :3].T + pre[:3, 3] + vec

    field, affine = nifti_lps(out / "displacement.nii.gz")
    index = (x - affine[:3, 3]) @ np.linalg.inv(affine[:3, :3]).T
    rounded = np.rint(index)
    off_grid = float(np.abs(index - rounded).max())
    r = rounded.astype(int)
    d = field[r[..., 0], r[..., 1], r[..., 2], 0, :]
    return {
        "nodes": int(nx * ny * nz),
        "off_grid_max": off_grid,
        "max_error_mm": float(np.abs(target - (x + d)).max()),
    }


def check_nm(ds, out):
    frames = ds.pixel_array.astype(float) * float(ds.RescaleSlope) + float(ds.RescaleIntercept)
    if frames.ndim == 2:
        frames = frames[None]
    det = ds.DetectorInformationSequence[0]
    iop = np.array(det.ImageOrientationPatient, dtype=float)
    row, col = iop[:3], iop[3:]
    normal = np.cross(row, col)
    dr, dc = (float(v) for v in ds.PixelSpacing)
    dz = float(ds.SpacingBetweenSlices)
    a = np.eye(4)
    a[:3, 0], a[:3, 1], a[:3, 2] = row * dc, col * dr, normal * dz
    a[:3, 3] = np.array(det.ImagePositionPatient, dtype=float)

    volume, affine = nifti_lps(out / "spect_on_cta.nii.gz")
    to_nifti = np.linalg.inv(affine) @ a
    perm = np.rint(to_nifti)
    off_grid = float(np.abs(to_nifti - perm).max())
    nf, nr, nc = frames.shape
    k, j, i = np.meshgrid(np.arange(nf), np.arange(nr), np.arange(nc), indexing="ij")
    ijk = np.stack([i, j, k, np.ones_like(i)], axis=-1) @ perm.T
    ijk = ijk[..., :3].astype(int)
    expected = volume[ijk[..., 0], ijk[..., 1], ijk[..., 2]]
    return {
        "frames": int(nf),
        "off_grid_max": off_grid,
        "max_error": float(np.abs(frames - expected).max()),
        "slope": float(ds.RescaleSlope),
    }


def main():
    out = pathlib.Path(sys.argv[1])
    result = {"read": []}
    for path in sorted(out.glob("*.dcm")):
        ds = pydicom.dcmread(str(path))
        if "PixelData" in ds:
            _ = ds.pixel_array
        result["read"].append(path.name)
        if path.name == "deformable_registration.dcm":
            result["dsr"] = check_dsr(ds, out)
        elif path.name == "spect_on_cta.dcm":
            result["nm"] = check_nm(ds, out)
        elif path.name == "registration.dcm":
            ms = ds.RegistrationSequence[1].MatrixRegistrationSequence[0].MatrixSequence[0]
            result["reg_matrix"] = [float(v) for v in ms.FrameOfReferenceTransformationMatrix]
    print(json.dumps(result))


if __name__ == "__main__":
    main()
