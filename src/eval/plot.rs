//! Line plots as PNG (training curves): axes, ticks, one polyline per series and a legend, drawn with the renderer's bitmap font.

use image::{Rgb, RgbImage};

use crate::render::font::draw_text;

/// One curve: its legend name, colour and points `(x, y)`.
#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    pub color: [u8; 3],
    pub points: Vec<(f64, f64)>,
}

/// A plot's title, axis names and whether y is drawn on a log10 scale.
#[derive(Debug, Clone)]
pub struct PlotSpec {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub log_y: bool,
}

/// Distinct colours for up to 10 series (then they repeat).
pub const PALETTE: [[u8; 3]; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];

const MARGIN_LEFT: u32 = 80;
const MARGIN_RIGHT: u32 = 190;
const MARGIN_TOP: u32 = 36;
const MARGIN_BOTTOM: u32 = 48;

/// Draws `series` into a `width x height` image. Non-finite points (and non-positive ones on
/// a log axis) are skipped; an empty plot still gets its axes.
pub fn line_plot(spec: &PlotSpec, series: &[Series], width: u32, height: u32) -> RgbImage {
    let width = width.max(MARGIN_LEFT + MARGIN_RIGHT + 40);
    let height = height.max(MARGIN_TOP + MARGIN_BOTTOM + 40);
    let mut img = RgbImage::from_pixel(width, height, Rgb([255, 255, 255]));
    let ty = |y: f64| if spec.log_y { y.log10() } else { y };
    let usable = |&(x, y): &(f64, f64)| x.is_finite() && y.is_finite() && (!spec.log_y || y > 0.0);
    let pts: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|s| {
            s.points
                .iter()
                .filter(|p| usable(p))
                .map(|&(x, y)| (x, ty(y)))
        })
        .collect();
    let (x0, x1) = padded_range(pts.iter().map(|p| p.0));
    let (y0, y1) = padded_range(pts.iter().map(|p| p.1));
    let (left, top) = (MARGIN_LEFT as f64, MARGIN_TOP as f64);
    let (pw, ph) = (
        (width - MARGIN_LEFT - MARGIN_RIGHT) as f64,
        (height - MARGIN_TOP - MARGIN_BOTTOM) as f64,
    );
    let to_px = |x: f64, y: f64| {
        (
            left + (x - x0) / (x1 - x0) * pw,
            top + ph - (y - y0) / (y1 - y0) * ph,
        )
    };
    let black = [0, 0, 0];
    let grey = [225, 225, 225];
    for k in 0..=4 {
        let f = k as f64 / 4.0;
        let (yv, xv) = (y0 + f * (y1 - y0), x0 + f * (x1 - x0));
        let (_, py) = to_px(x0, yv);
        let (px, _) = to_px(xv, y0);
        line(&mut img, (left, py), (left + pw, py), grey);
        line(&mut img, (px, top), (px, top + ph), grey);
        let y_text = if spec.log_y {
            format_num(10f64.powf(yv))
        } else {
            format_num(yv)
        };
        draw_text(
            &mut img,
            [4, (py as u32).saturating_sub(3)],
            1,
            &y_text,
            black,
        );
        draw_text(
            &mut img,
            [(px as u32).saturating_sub(10), (top + ph) as u32 + 6],
            1,
            &format_num(xv),
            black,
        );
    }
    line(&mut img, (left, top), (left, top + ph), black);
    line(&mut img, (left, top + ph), (left + pw, top + ph), black);
    draw_text(&mut img, [MARGIN_LEFT, 10], 2, &spec.title, black);
    draw_text(
        &mut img,
        [MARGIN_LEFT + (pw as u32) / 2 - 30, height - 18],
        1,
        &spec.x_label,
        black,
    );
    let y_label = if spec.log_y {
        format!("{} (LOG)", spec.y_label)
    } else {
        spec.y_label.clone()
    };
    draw_text(&mut img, [4, MARGIN_TOP - 14], 1, &y_label, black);
    for (i, s) in series.iter().enumerate() {
        let mut prev: Option<(f64, f64)> = None;
        for &(x, y) in s.points.iter().filter(|p| usable(p)) {
            let p = to_px(x, ty(y));
            if let Some(q) = prev {
                thick_line(&mut img, q, p, s.color);
            }
            prev = Some(p);
        }
        let ly = MARGIN_TOP + 6 + 14 * i as u32;
        let lx = width - MARGIN_RIGHT + 12;
        thick_line(
            &mut img,
            (lx as f64, ly as f64 + 3.0),
            (lx as f64 + 18.0, ly as f64 + 3.0),
            s.color,
        );
        draw_text(&mut img, [lx + 24, ly], 1, &s.name, black);
    }
    img
}

/// `[min, max]` of the values with 5% padding; a unit range around a single value or none.
fn padded_range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
        (a.min(v), b.max(v))
    });
    if !lo.is_finite() || !hi.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-12 {
        return (lo - 0.5, hi + 0.5);
    }
    let pad = 0.05 * (hi - lo);
    (lo - pad, hi + pad)
}

fn format_num(v: f64) -> String {
    let a = v.abs();
    if a != 0.0 && !(1e-2..1e4).contains(&a) {
        format!("{v:.1e}").to_uppercase()
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else {
        format!("{v:.3}")
    }
}

fn put(img: &mut RgbImage, x: i64, y: i64, color: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, Rgb(color));
    }
}

/// A one-pixel line (DDA).
fn line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), color: [u8; 3]) {
    let steps = (b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil().max(1.0) as usize;
    for k in 0..=steps {
        let t = k as f64 / steps as f64;
        let (x, y) = (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1));
        put(img, x.round() as i64, y.round() as i64, color);
    }
}

fn thick_line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), color: [u8; 3]) {
    for (dx, dy) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0)] {
        line(img, (a.0 + dx, a.1 + dy), (b.0 + dx, b.1 + dy), color);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(log_y: bool) -> PlotSpec {
        PlotSpec {
            title: "T".into(),
            x_label: "EPOCH".into(),
            y_label: "LOSS".into(),
            log_y,
        }
    }

    #[test]
    fn series_are_drawn_in_their_colour_inside_the_plot_area() {
        let red = [250, 0, 0];
        let s = Series {
            name: "A".into(),
            color: red,
            points: vec![(0.0, 1.0), (10.0, 0.1)],
        };
        let img = line_plot(&spec(true), &[s], 400, 300);
        let plot_area = img.enumerate_pixels().filter(|(x, y, p)| {
            p.0 == red
                && *x > MARGIN_LEFT
                && *x < 400 - MARGIN_RIGHT
                && *y > MARGIN_TOP
                && *y < 300 - MARGIN_BOTTOM
        });
        assert!(plot_area.count() > 100);
        // the line falls from top-left to bottom-right: the left end is higher
        let ys: Vec<u32> = img
            .enumerate_pixels()
            .filter(|(x, _, p)| p.0 == red && *x < 120)
            .map(|(_, y, _)| y)
            .collect();
        let ye: Vec<u32> = img
            .enumerate_pixels()
            .filter(|(x, _, p)| p.0 == red && *x > 180 && *x < 210)
            .map(|(_, y, _)| y)
            .collect();
        assert!(!ys.is_empty() && !ye.is_empty());
        assert!(ys.iter().min() < ye.iter().min());
    }

    #[test]
    fn bad_points_are_skipped_and_empty_plots_have_axes() {
        let s = Series {
            name: "B".into(),
            color: [0, 0, 250],
            points: vec![(0.0, f64::NAN), (1.0, -1.0)],
        };
        let img = line_plot(&spec(true), &[s], 300, 200);
        let in_plot = img.enumerate_pixels().filter(|(x, y, p)| {
            p.0 == [0, 0, 250]
                && *x < 300 - MARGIN_RIGHT
                && *y > MARGIN_TOP
                && *y < 200 - MARGIN_BOTTOM
        });
        assert_eq!(in_plot.count(), 0, "no usable point: no line");
        let black = img.pixels().filter(|p| p.0 == [0, 0, 0]).count();
        assert!(black > 100, "axes drawn");
        assert_eq!(padded_range([].into_iter()), (0.0, 1.0));
        assert_eq!(padded_range([2.0].into_iter()), (1.5, 2.5));
    }
}
