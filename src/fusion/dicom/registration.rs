//! Spatial Registration and Deformable Spatial Registration objects.
//!
//! Directions (PS3.3 C.20.2.1.1, C.20.3.1.1; PS3.17 Annex O):
//! - a Spatial Registration matrix maps a point of the item's frame of
//!   reference (the SPECT's) **into** the registration's own frame (the
//!   CTA's): it is the job's SPECT → CTA linear part;
//! - a Deformable Spatial Registration is applied to *registered* (CTA)
//!   coordinates and yields the point to sample in the *source* (SPECT)
//!   frame: `x_spect = M_pre · x + D(x)`. So its pre-deformation matrix is
//!   the CTA → SPECT linear part (the inverse of the REG's matrix, what
//!   `transform.tfm` holds) and `D(x) = x + d(x) − M_pre · x` is the residual
//!   of `displacement.nii.gz`'s `d`: the two together are exactly its map.

use super::encode::{ds, put, put_ds, put_seq, put_strs};
use super::{code, to_part10, DicomError, ResultStudy, SeriesInfo};
use crate::fusion::DisplacementGrid;
use crate::imaging::Geometry;
use dicom_core::value::PrimitiveValue;
use dicom_core::{DataElement, VR};
use dicom_dictionary_std::{tags, uids};
use dicom_object::InMemDicomObject;
use nalgebra::{Matrix3, Matrix4, Point3};

/// Frame of Reference Transformation Matrix Type (0070,030C), from the matrix.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MatrixType {
    /// A proper rotation and a translation.
    Rigid,
    /// A rotation, a translation and a scale along each axis (`R · diag(s)`).
    RigidScale,
    /// Anything else affine (shear, reflection).
    Affine,
}

/// Relative tolerance of the classification: far above the rounding of a
/// matrix composed in f64, far below any deliberate scale or shear.
const CLASSIFY_TOLERANCE: f64 = 1e-6;

impl MatrixType {
    /// Classifies the 3×3 part of `m` (the bottom row must be `0 0 0 1`).
    pub fn classify(m: &Matrix4<f64>) -> Self {
        let a: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        let gram = a.transpose() * a;
        let scale2 = (gram.trace() / 3.0).max(f64::MIN_POSITIVE);
        let off_diagonal = (0..3)
            .flat_map(|r| (0..3).filter(move |&c| c != r).map(move |c| (r, c)))
            .map(|(r, c)| gram[(r, c)].abs())
            .fold(0.0, f64::max);
        let projective = (0..3).any(|c| m[(3, c)] != 0.0) || m[(3, 3)] != 1.0;
        if projective || a.determinant() <= 0.0 || off_diagonal > CLASSIFY_TOLERANCE * scale2 {
            return MatrixType::Affine;
        }
        let unit = (0..3).all(|c| (gram[(c, c)] - 1.0).abs() <= CLASSIFY_TOLERANCE);
        if unit {
            MatrixType::Rigid
        } else {
            MatrixType::RigidScale
        }
    }

    /// The defined term.
    pub fn as_str(self) -> &'static str {
        match self {
            MatrixType::Rigid => "RIGID",
            MatrixType::RigidScale => "RIGID_SCALE",
            MatrixType::Affine => "AFFINE",
        }
    }
}

/// How the registration was obtained (Registration Type Code Sequence,
/// CID 7100 "RCS Registration Method Type").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RegistrationMethod {
    /// The scanners' coordinates were trusted (`scanner`): DCM 125023.
    AcquisitionEquipment,
    /// Computed from the image content (the automatic methods): DCM 125024.
    ImageContent,
    /// Supplied by the caller (`manual`): no code (the sequence stays empty).
    Unspecified,
}

impl RegistrationMethod {
    fn codes(self) -> Vec<InMemDicomObject> {
        match self {
            RegistrationMethod::AcquisitionEquipment => {
                vec![code("125023", "DCM", "Acquisition Equipment Alignment")]
            }
            RegistrationMethod::ImageContent => {
                vec![code("125024", "DCM", "Image Content-based Alignment")]
            }
            RegistrationMethod::Unspecified => Vec::new(),
        }
    }
}

fn matrix_item(m: &Matrix4<f64>) -> InMemDicomObject {
    let mut item = InMemDicomObject::new_empty();
    let values: Vec<f64> = (0..4)
        .flat_map(|r| (0..4).map(move |c| (r, c)))
        .map(|(r, c)| m[(r, c)])
        .collect();
    put_ds(
        &mut item,
        tags::FRAME_OF_REFERENCE_TRANSFORMATION_MATRIX,
        &values,
    );
    put(
        &mut item,
        tags::FRAME_OF_REFERENCE_TRANSFORMATION_MATRIX_TYPE,
        VR::CS,
        MatrixType::classify(m).as_str(),
    );
    item
}

fn registration_item(
    frame: &str,
    images: Vec<InMemDicomObject>,
    m: &Matrix4<f64>,
    codes: Vec<InMemDicomObject>,
) -> InMemDicomObject {
    let mut matrix_registration = InMemDicomObject::new_empty();
    put_seq(
        &mut matrix_registration,
        tags::REGISTRATION_TYPE_CODE_SEQUENCE,
        codes,
    );
    put_seq(
        &mut matrix_registration,
        tags::MATRIX_SEQUENCE,
        vec![matrix_item(m)],
    );
    let mut item = InMemDicomObject::new_empty();
    if !images.is_empty() {
        put_seq(&mut item, tags::REFERENCED_IMAGE_SEQUENCE, images);
    }
    put(&mut item, tags::FRAME_OF_REFERENCE_UID, VR::UI, frame);
    put_seq(
        &mut item,
        tags::MATRIX_REGISTRATION_SEQUENCE,
        vec![matrix_registration],
    );
    item
}

/// Series numbers of the result series, far from a scanner's own.
pub(super) const REG_SERIES: u32 = 9001;
pub(super) const DREG_SERIES: u32 = 9002;

/// The Spatial Registration object: `spect_to_cta` (the job's whole linear
/// part, SPECT → CTA) registers the SPECT frame into the CTA frame; the CTA
/// frame is listed too, with the identity.
///
/// # Errors
/// [`DicomError::Encode`].
pub fn spatial_registration(
    study: &ResultStudy,
    spect_to_cta: &Matrix4<f64>,
    method: RegistrationMethod,
) -> Result<Vec<u8>, DicomError> {
    let mut o = study.header(
        uids::SPATIAL_REGISTRATION_STORAGE,
        &SeriesInfo {
            modality: "REG",
            number: REG_SERIES,
            description: "SPECT to CTA registration, linear part",
        },
        Some(&study.cta_frame_of_reference_uid),
    );
    study.enhanced_equipment(&mut o);
    study.content(
        &mut o,
        "SPECT_TO_CTA",
        "SPECT to CTA registration: linear part of the fused transform",
    );
    put_seq(
        &mut o,
        tags::REGISTRATION_SEQUENCE,
        vec![
            registration_item(
                &study.cta_frame_of_reference_uid,
                study.image_references(study.cta()),
                &Matrix4::identity(),
                vec![code("125021", "DCM", "Frame of Reference Identity")],
            ),
            registration_item(
                &study.spect_frame_of_reference_uid,
                study.image_references(study.spect()),
                spect_to_cta,
                method.codes(),
            ),
        ],
    );
    study.common_instance_reference(&mut o);
    to_part10(o)
}

/// The displacement field on a grid with axial orientation
/// (Image Orientation (Patient) `1\0\0\0\1\0`), which 3D Slicer's reader requires.
#[derive(Debug, Clone, PartialEq)]
pub struct AxialGrid {
    /// Node positions: identity direction.
    pub geometry: Geometry,
    /// `d(x)` (CTA → SPECT, LPS mm) per node, `i` fastest.
    pub cta_to_spect_mm: Vec<[f32; 3]>,
    /// Whether these are the field's own nodes, reordered (its grid's axes
    /// are the patient axes, possibly reversed); otherwise the field was
    /// sampled trilinearly (clamped at its edges) on a grid covering it.
    pub exact: bool,
}

/// The field on an axial grid: its own nodes when its axes are the patient
/// axes (any of them reversed, e.g. a feet-first CTA), else trilinearly
/// resampled at the field's finest spacing on the bounding box of its nodes.
///
/// # Errors
/// [`DicomError::Input`] when the field's length does not match its grid.
pub fn axial_grid(field: &DisplacementGrid) -> Result<AxialGrid, DicomError> {
    let g = &field.geometry;
    if field.cta_to_spect_mm.len() != g.voxel_count() {
        return Err(DicomError::Input(format!(
            "field holds {} vectors but its grid needs {}",
            field.cta_to_spect_mm.len(),
            g.voxel_count()
        )));
    }
    let signs: Option<[f64; 3]> = (0..3)
        .map(|c| {
            let col = g.direction[c];
            let others = (0..3).filter(|&r| r != c).all(|r| col[r].abs() < 1e-9);
            (others && (col[c].abs() - 1.0).abs() < 1e-9).then_some(col[c].signum())
        })
        .collect::<Option<Vec<f64>>>()
        .map(|v| [v[0], v[1], v[2]]);
    let map_err = |e: crate::imaging::GeometryError| DicomError::Input(e.to_string());
    if let Some(signs) = signs {
        let [nx, ny, nz] = g.dims;
        let mut origin = g.origin;
        for c in 0..3 {
            if signs[c] < 0.0 {
                origin[c] -= g.spacing[c] * (g.dims[c] - 1) as f64;
            }
        }
        let geometry = Geometry::axis_aligned(g.dims, g.spacing, origin).map_err(map_err)?;
        let flip = |v: usize, n: usize, c: usize| if signs[c] < 0.0 { n - 1 - v } else { v };
        let mut out = Vec::with_capacity(g.voxel_count());
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    let (si, sj, sk) = (flip(i, nx, 0), flip(j, ny, 1), flip(k, nz, 2));
                    out.push(field.cta_to_spect_mm[si + nx * (sj + ny * sk)]);
                }
            }
        }
        return Ok(AxialGrid {
            geometry,
            cta_to_spect_mm: out,
            exact: true,
        });
    }
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for corner in 0..8 {
        let ijk = Point3::new(
            if corner & 1 == 0 {
                0.0
            } else {
                (g.dims[0] - 1) as f64
            },
            if corner & 2 == 0 {
                0.0
            } else {
                (g.dims[1] - 1) as f64
            },
            if corner & 4 == 0 {
                0.0
            } else {
                (g.dims[2] - 1) as f64
            },
        );
        let p = g.index_to_point(&ijk);
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let step = g.spacing.iter().copied().fold(f64::INFINITY, f64::min);
    let dims: [usize; 3] = std::array::from_fn(|a| ((hi[a] - lo[a]) / step).ceil() as usize + 1);
    let geometry = Geometry::axis_aligned(dims, [step; 3], lo).map_err(map_err)?;
    let mut out = Vec::with_capacity(geometry.voxel_count());
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                let x = geometry.index_to_point(&Point3::new(i as f64, j as f64, k as f64));
                let d = field.cta_to_spect_displacement(&x);
                out.push([d.x as f32, d.y as f32, d.z as f32]);
            }
        }
    }
    Ok(AxialGrid {
        geometry,
        cta_to_spect_mm: out,
        exact: false,
    })
}

/// The Deformable Spatial Registration object of the whole map, registered
/// space the CTA frame, source the SPECT frame: the CTA → SPECT linear part
/// (`spect_to_cta_linear⁻¹`) as pre-deformation matrix and the residual of
/// `field` on its [`axial_grid`] as the vector grid.
///
/// # Errors
/// [`DicomError::Singular`] for a singular linear part,
/// [`DicomError::TooLarge`] for a grid over `u32` nodes per axis (never in
/// practice), [`DicomError::Input`], [`DicomError::Encode`].
pub fn deformable_registration(
    study: &ResultStudy,
    spect_to_cta_linear: &Matrix4<f64>,
    field: &DisplacementGrid,
    method: RegistrationMethod,
) -> Result<Vec<u8>, DicomError> {
    let pre = spect_to_cta_linear
        .try_inverse()
        .ok_or(DicomError::Singular)?;
    // the matrix as a reader sees it: the DS text, not our f64
    let pre = parse_ds_matrix(&pre);
    let grid = axial_grid(field)?;
    let g = &grid.geometry;
    let [nx, ny, _] = g.dims;
    let mut vectors = Vec::with_capacity(3 * g.voxel_count());
    for (n, d) in grid.cta_to_spect_mm.iter().enumerate() {
        let (i, j, k) = (n % nx, (n / nx) % ny, n / (nx * ny));
        let x = g.index_to_point(&Point3::new(i as f64, j as f64, k as f64));
        let target = x.coords + nalgebra::Vector3::new(d[0] as f64, d[1] as f64, d[2] as f64);
        let linear = pre.transform_point(&x);
        let residual = target - linear.coords;
        vectors.extend([residual.x as f32, residual.y as f32, residual.z as f32]);
    }
    let dims: Vec<u32> = g
        .dims
        .iter()
        .map(|&d| u32::try_from(d).map_err(|_| DicomError::TooLarge { dims: g.dims }))
        .collect::<Result<_, _>>()?;

    let mut o = study.header(
        uids::DEFORMABLE_SPATIAL_REGISTRATION_STORAGE,
        &SeriesInfo {
            modality: "REG",
            number: DREG_SERIES,
            description: "SPECT to CTA registration, deformable",
        },
        Some(&study.cta_frame_of_reference_uid),
    );
    study.enhanced_equipment(&mut o);
    study.content(
        &mut o,
        "SPECT_TO_CTA_DEF",
        "SPECT to CTA: the fused transform, CTA points to SPECT points",
    );
    let mut grid_item = InMemDicomObject::new_empty();
    put_ds(&mut grid_item, tags::IMAGE_POSITION_PATIENT, &g.origin);
    put_strs(
        &mut grid_item,
        tags::IMAGE_ORIENTATION_PATIENT,
        VR::DS,
        &["1", "0", "0", "0", "1", "0"],
    );
    grid_item.put(DataElement::new(
        tags::GRID_DIMENSIONS,
        VR::UL,
        PrimitiveValue::U32(dims.into()),
    ));
    grid_item.put(DataElement::new(
        tags::GRID_RESOLUTION,
        VR::FD,
        PrimitiveValue::F64(g.spacing.to_vec().into()),
    ));
    grid_item.put(DataElement::new(
        tags::VECTOR_GRID_DATA,
        VR::OF,
        PrimitiveValue::F32(vectors.into()),
    ));
    let mut item = InMemDicomObject::new_empty();
    let spect_images = study.image_references(study.spect());
    if !spect_images.is_empty() {
        put_seq(&mut item, tags::REFERENCED_IMAGE_SEQUENCE, spect_images);
    }
    put(
        &mut item,
        tags::SOURCE_FRAME_OF_REFERENCE_UID,
        VR::UI,
        &study.spect_frame_of_reference_uid,
    );
    put_seq(
        &mut item,
        tags::REGISTRATION_TYPE_CODE_SEQUENCE,
        method.codes(),
    );
    put_seq(
        &mut item,
        tags::PRE_DEFORMATION_MATRIX_REGISTRATION_SEQUENCE,
        vec![matrix_item(&pre)],
    );
    put_seq(
        &mut item,
        tags::DEFORMABLE_REGISTRATION_GRID_SEQUENCE,
        vec![grid_item],
    );
    put_seq(&mut o, tags::DEFORMABLE_REGISTRATION_SEQUENCE, vec![item]);
    // General Reference: the registered (CTA) images
    let cta_images = study.image_references(study.cta());
    if !cta_images.is_empty() {
        put_seq(&mut o, tags::REFERENCED_IMAGE_SEQUENCE, cta_images);
    }
    study.common_instance_reference(&mut o);
    to_part10(o)
}

/// `m` rounded through its Decimal String text, as a reader parses it.
fn parse_ds_matrix(m: &Matrix4<f64>) -> Matrix4<f64> {
    m.map(|v| ds(v).parse::<f64>().unwrap_or(v))
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{floats, items, matrix, read, text};
    use super::*;
    use crate::cancel::CancelFlag;
    use crate::registration::{DisplacementField, Similarity, Transform};
    use nalgebra::{Rotation3, Vector3};
    use std::sync::Arc;

    fn study() -> ResultStudy {
        ResultStudy::new(
            None,
            None,
            "test",
            "0.0.0",
            time::OffsetDateTime::UNIX_EPOCH,
        )
    }

    fn similarity(scale: f64) -> Matrix4<f64> {
        Similarity::from_scaled_axis(
            Vector3::new(0.2, -0.1, 0.3),
            scale,
            Vector3::new(12.0, -7.5, 30.25),
        )
        .to_matrix()
    }

    #[test]
    fn matrix_types_follow_the_matrix() {
        assert_eq!(MatrixType::classify(&similarity(1.0)), MatrixType::Rigid);
        assert_eq!(
            MatrixType::classify(&similarity(1.05)),
            MatrixType::RigidScale
        );
        let mut anisotropic = similarity(1.0);
        for r in 0..3 {
            anisotropic[(r, 2)] *= 1.2;
        }
        assert_eq!(MatrixType::classify(&anisotropic), MatrixType::RigidScale);
        let mut shear = similarity(1.0);
        shear[(0, 1)] += 0.1;
        assert_eq!(MatrixType::classify(&shear), MatrixType::Affine);
        let mirror = Matrix4::from_diagonal(&nalgebra::Vector4::new(-1.0, 1.0, 1.0, 1.0));
        assert_eq!(MatrixType::classify(&mirror), MatrixType::Affine);
    }

    /// The point oracle of the REG direction: its matrix maps SPECT points
    /// to where the registration puts them in CTA space (not back).
    #[test]
    fn spatial_registration_maps_spect_points_into_the_cta_frame() {
        let s = study();
        let m = similarity(1.03);
        let obj = read(&spatial_registration(&s, &m, RegistrationMethod::ImageContent).unwrap());
        assert_eq!(
            text(&obj, tags::SOP_CLASS_UID),
            uids::SPATIAL_REGISTRATION_STORAGE
        );
        assert_eq!(text(&obj, tags::MODALITY), "REG");
        assert_eq!(
            text(&obj, tags::FRAME_OF_REFERENCE_UID),
            s.cta_frame_of_reference_uid
        );
        let regs = items(&obj, tags::REGISTRATION_SEQUENCE);
        assert_eq!(regs.len(), 2);
        let read_item = |item: &InMemDicomObject| {
            let mr = &items(item, tags::MATRIX_REGISTRATION_SEQUENCE)[0];
            let ms = &items(mr, tags::MATRIX_SEQUENCE)[0];
            (
                text(item, tags::FRAME_OF_REFERENCE_UID),
                matrix(ms, tags::FRAME_OF_REFERENCE_TRANSFORMATION_MATRIX),
                text(ms, tags::FRAME_OF_REFERENCE_TRANSFORMATION_MATRIX_TYPE),
            )
        };
        let (cta_frame, identity, kind) = read_item(&regs[0]);
        assert_eq!(cta_frame, s.cta_frame_of_reference_uid);
        assert_eq!(identity, Matrix4::identity());
        assert_eq!(kind, "RIGID");
        let (spect_frame, back, kind) = read_item(&regs[1]);
        assert_eq!(spect_frame, s.spect_frame_of_reference_uid);
        assert_eq!(kind, "RIGID_SCALE");
        for p in [
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(-120.0, 80.0, 35.0),
            Point3::new(60.5, -40.25, -200.0),
        ] {
            let expected = m.transform_point(&p);
            assert!((back.transform_point(&p) - expected).norm() < 1e-6);
        }
    }

    #[derive(Debug)]
    struct Bulge;
    impl DisplacementField for Bulge {
        fn displacement(&self, p: &Point3<f64>) -> Vector3<f64> {
            let r2 = (p - Point3::new(10.0, 5.0, -20.0)).norm_squared();
            let g = (-r2 / (2.0 * 12.0f64.powi(2))).exp();
            Vector3::new(2.5 * g, -2.0 * g, 1.0 * g)
        }
        fn describe(&self) -> serde_json::Value {
            serde_json::json!({"kind": "bulge"})
        }
    }

    /// What a reader computes from the object: `x ↦ M_pre·x + D(x)` at the
    /// grid nodes, with the node positions from IPP, IOP and the resolution.
    fn dsr_map(bytes: &[u8]) -> Vec<(Point3<f64>, Point3<f64>)> {
        let obj = read(bytes);
        assert_eq!(
            text(&obj, tags::SOP_CLASS_UID),
            uids::DEFORMABLE_SPATIAL_REGISTRATION_STORAGE
        );
        let item = &items(&obj, tags::DEFORMABLE_REGISTRATION_SEQUENCE)[0];
        let pre_item = &items(item, tags::PRE_DEFORMATION_MATRIX_REGISTRATION_SEQUENCE)[0];
        let pre = matrix(pre_item, tags::FRAME_OF_REFERENCE_TRANSFORMATION_MATRIX);
        let grid = &items(item, tags::DEFORMABLE_REGISTRATION_GRID_SEQUENCE)[0];
        assert_eq!(
            floats(grid, tags::IMAGE_ORIENTATION_PATIENT),
            vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
        );
        let ipp = floats(grid, tags::IMAGE_POSITION_PATIENT);
        let res = floats(grid, tags::GRID_RESOLUTION);
        let dims: Vec<usize> = floats(grid, tags::GRID_DIMENSIONS)
            .iter()
            .map(|&d| d as usize)
            .collect();
        let v = grid
            .element(tags::VECTOR_GRID_DATA)
            .unwrap()
            .to_multi_float32()
            .unwrap();
        assert_eq!(v.len(), 3 * dims[0] * dims[1] * dims[2]);
        (0..dims[0] * dims[1] * dims[2])
            .map(|n| {
                let (i, j, k) = (
                    n % dims[0],
                    (n / dims[0]) % dims[1],
                    n / (dims[0] * dims[1]),
                );
                let x = Point3::new(
                    ipp[0] + i as f64 * res[0],
                    ipp[1] + j as f64 * res[1],
                    ipp[2] + k as f64 * res[2],
                );
                let d = Vector3::new(v[3 * n] as f64, v[3 * n + 1] as f64, v[3 * n + 2] as f64);
                (x, pre.transform_point(&x) + d)
            })
            .collect()
    }

    fn feet_first_cta() -> Geometry {
        // negative slice step and a flipped row: a feet-first axial CTA
        let d = Matrix3::from_diagonal(&Vector3::new(-1.0, 1.0, -1.0));
        Geometry::new([30, 24, 20], [1.5, 1.5, 2.0], [40.0, -30.0, 25.0], d).unwrap()
    }

    /// The DSR read back is the map `displacement.nii.gz` holds (node by
    /// node, on the CTA's own nodes reordered), and that map is `T⁻¹`.
    #[test]
    fn deformable_registration_grid_is_the_displacement_field_map() {
        let s = study();
        let m = similarity(0.97);
        let t = Transform::linear(m).then(Transform::displacement(Arc::new(Bulge)));
        let cta = feet_first_cta();
        let (field, _) =
            DisplacementGrid::from_transform(&t, &cta, 2.0, &CancelFlag::new()).unwrap();
        let bytes =
            deformable_registration(&s, &m, &field, RegistrationMethod::ImageContent).unwrap();
        let map = dsr_map(&bytes);
        assert_eq!(map.len(), field.geometry.voxel_count());
        let mut worst_field = 0.0f64;
        let mut worst_exact = 0.0f64;
        for (x, y) in &map {
            // every DSR node is a field node: no interpolation in between
            let ijk = field.geometry.point_to_index(x);
            for a in 0..3 {
                assert!((ijk[a] - ijk[a].round()).abs() < 1e-6, "{ijk}");
            }
            worst_field = worst_field.max((field.cta_to_spect(x) - y).norm());
            worst_exact = worst_exact.max((t.apply(y) - x).norm());
        }
        assert!(worst_field < 1e-3, "DSR vs field {worst_field} mm");
        // the field's own inversion error, not the DICOM's
        assert!(worst_exact < 0.05, "T(DSR(x)) vs x {worst_exact} mm");
    }

    /// An oblique CTA grid is resampled onto an axial grid; the map read
    /// back equals the field's trilinear value at every node.
    #[test]
    fn oblique_field_is_resampled_onto_an_axial_grid() {
        let s = study();
        let m = similarity(1.0);
        let r = Rotation3::from_euler_angles(0.2, 0.0, 0.35);
        let cta = Geometry::new(
            [24, 20, 16],
            [1.0, 1.0, 1.5],
            [5.0, -3.0, 40.0],
            *r.matrix(),
        )
        .unwrap();
        let t = Transform::linear(m);
        let (field, _) =
            DisplacementGrid::from_transform(&t, &cta, 2.0, &CancelFlag::new()).unwrap();
        let axial = axial_grid(&field).unwrap();
        assert!(!axial.exact);
        let bytes =
            deformable_registration(&s, &m, &field, RegistrationMethod::Unspecified).unwrap();
        let minv = m.try_inverse().unwrap();
        let mut inside = 0;
        for (x, y) in dsr_map(&bytes) {
            assert!((field.cta_to_spect(&x) - y).norm() < 1e-3);
            // linear: on the field's own extent (not the clamped corners
            // of the box around it) the map is exactly T⁻¹
            let ijk = field.geometry.point_to_index(&x);
            if (0..3).all(|a| ijk[a] >= 0.0 && ijk[a] <= (field.geometry.dims[a] - 1) as f64) {
                inside += 1;
                assert!((minv.transform_point(&x) - y).norm() < 1e-3);
            }
        }
        assert!(inside > 100, "{inside} nodes inside");
    }
}
