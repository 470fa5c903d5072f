//! The debug picture: what the landmark algorithm chose, for a person to check.
//!
//! Four orthographic panels (800 × 800 PNG, each panel scaled to fit):
//! 1. CTA seen across the junction plane (horizontal: groove line, A to the
//!    right; vertical: long axis, apex down): LV grey-red, RV green, contact
//!    points yellow, Bézier landmarks black, candidates blue, apex magenta.
//! 2. CTA short-axis view (looking along the long axis): junction-plane trace
//!    in yellow, septum up.
//! 3. SPECT short-axis view: denoised LV points, RANSAC circle, chosen
//!    junction-plane trace, landmarks; septum up.
//! 4. After coarse registration, in panel 1's frame: CTA LV red, registered
//!    SPECT blue, CTA landmarks black, registered SPECT landmarks cyan.

use super::cta::CtaLandmarks;
use super::spect::SpectLandmarks;
use nalgebra::{Point2, Point3, Vector3};

const PANEL: usize = 400;
const SIZE: usize = 2 * PANEL;
const MARGIN: f64 = 16.0;

type Rgb = [u8; 3];
const LV: Rgb = [200, 120, 120];
const RV: Rgb = [90, 170, 90];
const CONTACT: Rgb = [230, 200, 0];
const LANDMARK: Rgb = [0, 0, 0];
const CANDIDATE: Rgb = [20, 60, 230];
const APEX: Rgb = [200, 0, 200];
const PLANE: Rgb = [210, 170, 0];
const SPECT: Rgb = [70, 110, 220];
const SPECT_LANDMARK: Rgb = [0, 190, 210];
const CIRCLE: Rgb = [120, 120, 120];

struct Canvas {
    rgb: Vec<u8>,
}

impl Canvas {
    fn new() -> Self {
        Canvas {
            rgb: vec![255; SIZE * SIZE * 3],
        }
    }

    fn put(&mut self, x: i64, y: i64, c: Rgb) {
        if x >= 0 && y >= 0 && (x as usize) < SIZE && (y as usize) < SIZE {
            let i = (y as usize * SIZE + x as usize) * 3;
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }
}

/// One panel: a 2-D frame (origin, two unit axes) and a fit-to-panel scale.
struct Panel {
    origin: Point3<f64>,
    right: Vector3<f64>,
    up: Vector3<f64>,
    offset: (usize, usize),
    centre: Point2<f64>,
    scale: f64,
}

impl Panel {
    fn new(
        origin: Point3<f64>,
        right: Vector3<f64>,
        up: Vector3<f64>,
        offset: (usize, usize),
        extent: &[&[Point3<f64>]],
    ) -> Self {
        let mut p = Panel {
            origin,
            right,
            up,
            offset,
            centre: Point2::origin(),
            scale: 1.0,
        };
        let (mut lo, mut hi) = (
            Point2::new(f64::INFINITY, f64::INFINITY),
            Point2::new(f64::NEG_INFINITY, f64::NEG_INFINITY),
        );
        for q in extent.iter().flat_map(|s| s.iter()) {
            let v = p.project(q);
            lo = Point2::new(lo.x.min(v.x), lo.y.min(v.y));
            hi = Point2::new(hi.x.max(v.x), hi.y.max(v.y));
        }
        if lo.x.is_finite() && hi.x.is_finite() {
            p.centre = Point2::from((lo.coords + hi.coords) / 2.0);
            let span = (hi.x - lo.x).max(hi.y - lo.y).max(1e-6);
            p.scale = (PANEL as f64 - 2.0 * MARGIN) / span;
        }
        p
    }

    fn project(&self, q: &Point3<f64>) -> Point2<f64> {
        let v = q - self.origin;
        Point2::new(v.dot(&self.right), v.dot(&self.up))
    }

    fn pixel(&self, q: &Point3<f64>) -> (i64, i64) {
        let v = self.project(q);
        let x = (v.x - self.centre.x) * self.scale + PANEL as f64 / 2.0 + self.offset.0 as f64;
        let y = PANEL as f64 / 2.0 - (v.y - self.centre.y) * self.scale + self.offset.1 as f64;
        (x.round() as i64, y.round() as i64)
    }

    fn inside(&self, x: i64, y: i64) -> bool {
        let (ox, oy) = (self.offset.0 as i64, self.offset.1 as i64);
        x >= ox && y >= oy && x < ox + PANEL as i64 && y < oy + PANEL as i64
    }

    fn points(&self, c: &mut Canvas, pts: &[Point3<f64>], colour: Rgb, radius: i64) {
        for q in pts {
            let (x, y) = self.pixel(q);
            for dy in -radius..=radius {
                for dx in -radius..=radius {
                    if self.inside(x + dx, y + dy) {
                        c.put(x + dx, y + dy, colour);
                    }
                }
            }
        }
    }

    fn segment(&self, c: &mut Canvas, a: &Point3<f64>, b: &Point3<f64>, colour: Rgb) {
        let (pa, pb) = (self.pixel(a), self.pixel(b));
        let steps = (pa.0 - pb.0)
            .abs()
            .max((pa.1 - pb.1).abs())
            .clamp(1, 4 * SIZE as i64);
        for k in 0..=steps {
            let t = k as f64 / steps as f64;
            let x = (pa.0 as f64 + t * (pb.0 - pa.0) as f64).round() as i64;
            let y = (pa.1 as f64 + t * (pb.1 - pa.1) as f64).round() as i64;
            if self.inside(x, y) {
                c.put(x, y, colour);
            }
        }
    }

    fn polyline(&self, c: &mut Canvas, pts: &[Point3<f64>], colour: Rgb) {
        for w in pts.windows(2) {
            self.segment(c, &w[0], &w[1], colour);
        }
    }

    fn frame(&self, c: &mut Canvas) {
        let (ox, oy) = (self.offset.0 as i64, self.offset.1 as i64);
        for k in 0..PANEL as i64 {
            for (x, y) in [
                (ox + k, oy),
                (ox + k, oy + PANEL as i64 - 1),
                (ox, oy + k),
                (ox + PANEL as i64 - 1, oy + k),
            ] {
                c.put(x, y, [180, 180, 180]);
            }
        }
    }
}

fn with_apex(apex: &Point3<f64>, groove: &[Point3<f64>]) -> Vec<Point3<f64>> {
    std::iter::once(*apex)
        .chain(groove.iter().copied())
        .collect()
}

/// A map of world points (for [`debug_png`]: the coarse SPECT → CTA similarity).
pub type PointMap<'a> = dyn Fn(&Point3<f64>) -> Point3<f64> + 'a;

/// Renders the debug picture as PNG bytes (see the module docs).
/// `spect_to_cta`, the coarse map (a closure, so the landmark stage does not
/// depend on the registration that consumes it), adds the fourth panel;
/// without it the panel stays empty.
///
/// # Panics
/// Never in practice: the image size is fixed and encoding into memory
/// cannot fail for a valid size.
pub fn debug_png(
    cta_lv: &[Point3<f64>],
    cta_rv: &[Point3<f64>],
    spect_lv: &[Point3<f64>],
    cta: &CtaLandmarks,
    spect: &SpectLandmarks,
    spect_to_cta: Option<&PointMap<'_>>,
) -> Vec<u8> {
    let mut canvas = Canvas::new();
    let geo = &cta.grooves;
    let n = cta.junction_plane.normal;
    let l = geo.short_axis_plane.normal; // towards the apex
    let u = geo.line_direction; // towards groove A
    let lm = &cta.landmarks;
    let all_cta_lm = lm.ordered();

    // 1. across the junction plane: right = A, up = base (apex down)
    let p1 = Panel::new(geo.line_origin, u, -l, (0, 0), &[cta_lv, cta_rv]);
    p1.points(&mut canvas, cta_lv, LV, 0);
    p1.points(&mut canvas, cta_rv, RV, 0);
    p1.points(&mut canvas, &cta.contact_points, CONTACT, 0);
    p1.polyline(&mut canvas, &with_apex(&lm.apex, &lm.groove_a), LANDMARK);
    p1.polyline(&mut canvas, &with_apex(&lm.apex, &lm.groove_b), LANDMARK);
    p1.points(&mut canvas, &all_cta_lm, LANDMARK, 2);
    p1.points(&mut canvas, &geo.candidates, CANDIDATE, 3);
    p1.points(&mut canvas, &[lm.apex], APEX, 3);
    p1.frame(&mut canvas);

    // 2. CTA short axis: right = A, up = septum (towards RV)
    let p2 = Panel::new(geo.line_origin, u, n, (PANEL, 0), &[cta_lv, cta_rv]);
    p2.points(&mut canvas, cta_lv, LV, 0);
    p2.points(&mut canvas, cta_rv, RV, 0);
    let reach = cta_lv
        .iter()
        .map(|p| (p - geo.line_origin).norm())
        .fold(0.0, f64::max);
    p2.segment(
        &mut canvas,
        &(geo.line_origin - u * reach),
        &(geo.line_origin + u * reach),
        PLANE,
    );
    p2.points(&mut canvas, &all_cta_lm, LANDMARK, 2);
    p2.points(&mut canvas, &geo.candidates, CANDIDATE, 3);
    p2.frame(&mut canvas);

    // 3. SPECT short axis: right = A, up = septum
    let sg = &spect.grooves;
    let [origin, e1, e2] = spect.circle_frame;
    let circle_pts: Vec<Point3<f64>> = (0..=180)
        .map(|k| {
            let t = k as f64 / 180.0 * std::f64::consts::TAU;
            Point3::from(origin)
                + e1 * (spect.circle.centre.x + spect.circle.radius * t.cos())
                + e2 * (spect.circle.centre.y + spect.circle.radius * t.sin())
        })
        .collect();
    let p3 = Panel::new(
        sg.line_origin,
        sg.line_direction,
        spect.junction_plane.normal,
        (0, PANEL),
        &[spect_lv],
    );
    p3.points(&mut canvas, spect_lv, [220, 200, 200], 0);
    p3.points(&mut canvas, &spect.kept_points, LV, 0);
    p3.polyline(&mut canvas, &circle_pts, CIRCLE);
    let s_reach = spect_lv
        .iter()
        .map(|p| (p - sg.line_origin).norm())
        .fold(0.0, f64::max);
    p3.segment(
        &mut canvas,
        &(sg.line_origin - sg.line_direction * s_reach),
        &(sg.line_origin + sg.line_direction * s_reach),
        PLANE,
    );
    p3.points(&mut canvas, &spect.landmarks.ordered(), LANDMARK, 2);
    p3.points(&mut canvas, &sg.candidates, CANDIDATE, 3);
    p3.frame(&mut canvas);

    // 4. after coarse registration, panel 1's frame
    if let Some(map) = spect_to_cta {
        let moved: Vec<Point3<f64>> = spect_lv.iter().map(map).collect();
        let moved_lm: Vec<Point3<f64>> = spect.landmarks.ordered().iter().map(map).collect();
        let p4 = Panel::new(geo.line_origin, u, -l, (PANEL, PANEL), &[cta_lv, &moved]);
        p4.points(&mut canvas, cta_lv, LV, 0);
        p4.points(&mut canvas, &moved, SPECT, 0);
        p4.points(&mut canvas, &all_cta_lm, LANDMARK, 2);
        p4.points(&mut canvas, &moved_lm, SPECT_LANDMARK, 2);
    }
    let p4_frame = Panel::new(geo.line_origin, u, -l, (PANEL, PANEL), &[]);
    p4_frame.frame(&mut canvas);

    let mut out = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut out, SIZE as u32, SIZE as u32);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header().expect("fixed-size PNG header");
        writer
            .write_image_data(&canvas.rgb)
            .expect("in-memory PNG encoding");
    }
    out
}
