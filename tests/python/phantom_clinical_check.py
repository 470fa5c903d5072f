"""Independent reading of a clinical-family phantom study with nibabel and pydicom.

Usage: phantom_clinical_check.py STUDY_DIR. The grids may be oblique (short-axis
SPECT), flipped (feet-first CTA) or run inferior (negative z step), so every
check is made in world terms (LPS mm): the NIfTI affines and the affines built
from the DICOM attributes alone must equal truth.json's geometry, the DICOM
voxels must equal the NIfTI voxels at the same world positions, and the truth
landmarks must fall on the same voxel through every reader. Prints a JSON
summary; exits non-zero (AssertionError) on any mismatch.
"""

import glob
import json
import os
import sys

import nibabel as nib
import numpy as np
import pydicom

LPS_FROM_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


def geometry_affine(g):
    """index->LPS affine of a cardiofuse Geometry record (direction stored as columns)."""
    d = np.array(g["direction"], dtype=float).T
    a = np.eye(4)
    a[:3, :3] = d @ np.diag(g["spacing"])
    a[:3, 3] = g["origin"]
    return a


def dicom_affine(iop, ipp, pixel_spacing, slice_step):
    """index->LPS affine from Image Orientation/Position (Patient), Pixel Spacing
    and the vector between consecutive slices."""
    row, col = np.array(iop[:3], float), np.array(iop[3:], float)
    a = np.eye(4)
    a[:3, 0] = row * float(pixel_spacing[1])  # along i = columns
    a[:3, 1] = col * float(pixel_spacing[0])  # along j = rows
    a[:3, 2] = slice_step
    a[:3, 3] = np.array(ipp, float)
    return a


def voxel_of(affine, point):
    ijk = np.linalg.inv(affine) @ np.append(np.asarray(point, float), 1.0)
    return tuple(int(v) for v in np.round(ijk[:3]))


def main(study):
    truth = json.load(open(os.path.join(study, "truth.json")))
    assert truth["config"]["family"] == "clinical"
    clinical = truth["generator"]["clinical"]
    summary = {"seed": truth["seed"], "generator_version": clinical["generator_version"]}
    g_cta, g_spect = truth["cta_geometry"], truth["spect_geometry"]

    cta_img = nib.load(os.path.join(study, "cta.nii.gz"))
    spect_img = nib.load(os.path.join(study, "spect.nii.gz"))
    cta, spect = np.asarray(cta_img.dataobj), np.asarray(spect_img.dataobj)
    cta_aff, spect_aff = LPS_FROM_RAS @ cta_img.affine, LPS_FROM_RAS @ spect_img.affine
    assert np.allclose(cta_aff, geometry_affine(g_cta), atol=1e-3), (cta_aff, geometry_affine(g_cta))
    assert np.allclose(spect_aff, geometry_affine(g_spect), atol=1e-3), (spect_aff, geometry_affine(g_spect))
    # qform agrees with sform (nibabel rebuilds it from the quaternion and qfac)
    assert np.allclose(cta_img.get_qform(), cta_img.get_sform(), atol=1e-3)
    assert np.allclose(spect_img.get_qform(), spect_img.get_sform(), atol=1e-3)

    # CT series: the instance order is the generator's k; affine from DICOM alone
    slices = [pydicom.dcmread(f) for f in glob.glob(os.path.join(study, "dicom", "cta", "*.dcm"))]
    slices.sort(key=lambda s: int(s.InstanceNumber))
    assert len(slices) == cta.shape[2]
    s0 = slices[0]
    ipps = np.array([np.array(s.ImagePositionPatient, float) for s in slices])
    steps = np.diff(ipps, axis=0)
    assert np.allclose(steps, steps[0], atol=1e-3), "uneven slice positions"
    ct_aff = dicom_affine(s0.ImageOrientationPatient, s0.ImagePositionPatient, s0.PixelSpacing, steps[0])
    assert np.allclose(ct_aff, geometry_affine(g_cta), atol=1e-3), (ct_aff, geometry_affine(g_cta))
    expected_position = "FFS" if clinical["cta"]["feet_first"] else "HFS"
    assert s0.PatientPosition == expected_position, (s0.PatientPosition, expected_position)
    vol = np.stack([s.pixel_array.T * float(s.RescaleSlope) + float(s.RescaleIntercept) for s in slices], axis=2)
    assert np.array_equal(vol, cta.astype(np.float64))
    # a reader that sorts by position along row x column gets the same world voxels
    normal = np.cross(np.array(s0.ImageOrientationPatient[:3], float), np.array(s0.ImageOrientationPatient[3:], float))
    by_normal = sorted(range(len(slices)), key=lambda k: float(normal @ ipps[k]))
    reversed_order = by_normal[0] != 0
    sorted_vol = vol[:, :, by_normal]
    sorted_aff = dicom_affine(s0.ImageOrientationPatient, ipps[by_normal[0]], s0.PixelSpacing, ipps[by_normal[1]] - ipps[by_normal[0]])
    for name in ["apex_mm", "lv_centre_mm", "base_centre_mm"]:
        p = truth["landmarks"]["cta"][name]
        a, b = voxel_of(cta_aff, p), voxel_of(sorted_aff, p)
        assert cta[a] == sorted_vol[b], (name, a, b)
        assert np.allclose(cta_aff @ np.append(a, 1.0), sorted_aff @ np.append(b, 1.0), atol=1e-3)
    summary["cta_direction_diagonal"] = [float(v) for v in np.diag(geometry_affine(g_cta)[:3, :3]) / g_cta["spacing"]]
    summary["cta_reader_reverses_slices"] = bool(reversed_order)
    summary["cta_patient_position"] = str(s0.PatientPosition)

    # NM multi-frame: oblique orientation through Image Orientation (Patient)
    nm = pydicom.dcmread(os.path.join(study, "dicom", "spect.dcm"))
    det = nm.DetectorInformationSequence[0]
    iop = np.array(det.ImageOrientationPatient, float)
    normal = np.cross(iop[:3], iop[3:])
    nm_aff = dicom_affine(iop, det.ImagePositionPatient, nm.PixelSpacing, normal * float(nm.SpacingBetweenSlices))
    assert np.allclose(nm_aff, geometry_affine(g_spect), atol=1e-3), (nm_aff, geometry_affine(g_spect))
    frames = nm.pixel_array
    nm_vol = np.transpose(frames, (2, 1, 0)).astype(np.float64)
    assert np.array_equal(nm_vol, spect.astype(np.float64))
    for name in ["apex_mm", "lv_centre_mm"]:
        p = truth["landmarks"]["spect"][name]
        assert voxel_of(nm_aff, p) == voxel_of(spect_aff, p), name
    d = geometry_affine(g_spect)[:3, :3] / np.array(g_spect["spacing"])
    summary["spect_orientation"] = clinical["spect"]["orientation"]
    summary["spect_k_axis"] = [float(v) for v in d[:, 2]]
    print(json.dumps(summary))


if __name__ == "__main__":
    main(sys.argv[1])
