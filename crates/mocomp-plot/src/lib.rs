//! Minimal, dependency-light line plots rendered to PNG bytes, fully
//! deterministic (same data -> same bytes), so figures can be golden-tested.

use embedded_graphics::{
    mono_font::{ascii::FONT_7X13, MonoTextStyle},
    pixelcolor::Rgb888,
    prelude::*,
    primitives::{Line, PrimitiveStyle, Rectangle},
    text::{Alignment, Text},
};
use thiserror::Error;

/// Errors of the plot crate.
#[derive(Debug, Error)]
pub enum PlotError {
    /// PNG encoding failed.
    #[error("PNG encoding failed: {0}")]
    Png(String),
    /// Nothing to draw or a bad size.
    #[error("bad plot: {0}")]
    Bad(String),
}

/// One line series.
#[derive(Debug, Clone)]
pub struct Series {
    pub label: String,
    pub color: [u8; 3],
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    /// Stroke width in pixels.
    pub width: u32,
}

/// One panel (axes) of a figure, stacked vertically.
#[derive(Debug, Clone, Default)]
pub struct Panel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
}

/// Standard colours (matplotlib's first ones: blue, orange, green, red).
pub const BLUE: [u8; 3] = [31, 119, 180];
pub const ORANGE: [u8; 3] = [255, 127, 14];
pub const GREEN: [u8; 3] = [44, 160, 44];
pub const RED: [u8; 3] = [214, 39, 40];
pub const GREY: [u8; 3] = [120, 120, 120];

struct Canvas {
    w: u32,
    h: u32,
    px: Vec<u8>,
}

impl OriginDimensions for Canvas {
    fn size(&self) -> Size {
        Size::new(self.w, self.h)
    }
}

impl DrawTarget for Canvas {
    type Color = Rgb888;
    type Error = core::convert::Infallible;
    fn draw_iter<I>(&mut self, pixels: I) -> Result<(), Self::Error>
    where
        I: IntoIterator<Item = Pixel<Self::Color>>,
    {
        for Pixel(p, c) in pixels {
            if p.x >= 0 && p.y >= 0 && (p.x as u32) < self.w && (p.y as u32) < self.h {
                let i = 3 * (p.y as usize * self.w as usize + p.x as usize);
                self.px[i] = c.r();
                self.px[i + 1] = c.g();
                self.px[i + 2] = c.b();
            }
        }
        Ok(())
    }
}

fn rgb(c: [u8; 3]) -> Rgb888 {
    Rgb888::new(c[0], c[1], c[2])
}

/// "Nice" tick positions covering [lo, hi].
fn ticks(lo: f64, hi: f64, target: usize) -> Vec<f64> {
    let span = (hi - lo).max(1e-12);
    let raw = span / target as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| span / s <= target as f64 + 0.5)
        .unwrap_or(10.0 * mag);
    let mut v = (lo / step).ceil() * step;
    let mut out = Vec::new();
    while v <= hi + 1e-9 * span {
        out.push(if v.abs() < 1e-9 * step { 0.0 } else { v });
        v += step;
    }
    out
}

fn fmt_tick(v: f64) -> String {
    if v.fract().abs() < 1e-9 {
        format!("{v:.0}")
    } else if (v * 10.0).fract().abs() < 1e-6 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}

/// Renders stacked panels into a PNG of `width` x `height` pixels.
pub fn render_png(panels: &[Panel], width: u32, height: u32) -> Result<Vec<u8>, PlotError> {
    if panels.is_empty() || width < 200 || height < 150 {
        return Err(PlotError::Bad(
            "need at least one panel and 200x150 pixels".into(),
        ));
    }
    let mut cv = Canvas {
        w: width,
        h: height,
        px: vec![255; (width * height * 3) as usize],
    };
    let text = MonoTextStyle::new(&FONT_7X13, Rgb888::BLACK);
    let grey = MonoTextStyle::new(&FONT_7X13, rgb([90, 90, 90]));
    let ph = height / panels.len() as u32;
    for (i, p) in panels.iter().enumerate() {
        let top = i as i32 * ph as i32;
        let (l, r, t, b) = (70i32, width as i32 - 20, top + 32, top + ph as i32 - 40);
        let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for s in &p.series {
            for (&x, &y) in s.x.iter().zip(&s.y) {
                if x.is_finite() && y.is_finite() {
                    x0 = x0.min(x);
                    x1 = x1.max(x);
                    y0 = y0.min(y);
                    y1 = y1.max(y);
                }
            }
        }
        if x0 > x1 {
            (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
        }
        if (x1 - x0).abs() < 1e-12 {
            x1 = x0 + 1.0;
        }
        let pad = 0.06 * (y1 - y0).max(1e-9);
        let (y0, y1) = if (y1 - y0).abs() < 1e-9 {
            (y0 - 1.0, y1 + 1.0)
        } else {
            (y0 - pad, y1 + pad)
        };
        let sx = |x: f64| l + ((x - x0) / (x1 - x0) * (r - l) as f64).round() as i32;
        let sy = |y: f64| b - ((y - y0) / (y1 - y0) * (b - t) as f64).round() as i32;
        // Grid and ticks.
        let grid = PrimitiveStyle::with_stroke(rgb([225, 225, 225]), 1);
        for v in ticks(y0, y1, 6) {
            let y = sy(v);
            let _ = Line::new(Point::new(l, y), Point::new(r, y))
                .into_styled(grid)
                .draw(&mut cv);
            let _ = Text::with_alignment(
                &fmt_tick(v),
                Point::new(l - 6, y + 4),
                grey,
                Alignment::Right,
            )
            .draw(&mut cv);
        }
        for v in ticks(x0, x1, 10) {
            let x = sx(v);
            let _ = Line::new(Point::new(x, t), Point::new(x, b))
                .into_styled(grid)
                .draw(&mut cv);
            let _ =
                Text::with_alignment(&fmt_tick(v), Point::new(x, b + 15), grey, Alignment::Center)
                    .draw(&mut cv);
        }
        let _ = Rectangle::new(Point::new(l, t), Size::new((r - l) as u32, (b - t) as u32))
            .into_styled(PrimitiveStyle::with_stroke(Rgb888::BLACK, 1))
            .draw(&mut cv);
        let _ = Text::new(&p.title, Point::new(l, top + 14), text).draw(&mut cv);
        let _ = Text::new(&p.y_label, Point::new(l, top + 28), grey).draw(&mut cv);
        let _ = Text::with_alignment(
            &p.x_label,
            Point::new((l + r) / 2, b + 30),
            grey,
            Alignment::Center,
        )
        .draw(&mut cv);
        // Series, clipped to the axes box, then the legend.
        for s in &p.series {
            let style = PrimitiveStyle::with_stroke(rgb(s.color), s.width.max(1));
            let mut prev: Option<Point> = None;
            for (&x, &y) in s.x.iter().zip(&s.y) {
                if !(x.is_finite() && y.is_finite()) {
                    prev = None;
                    continue;
                }
                let pt = Point::new(sx(x), sy(y).clamp(t, b));
                if let Some(q) = prev {
                    if q != pt {
                        let _ = Line::new(q, pt).into_styled(style).draw(&mut cv);
                    }
                }
                prev = Some(pt);
            }
        }
        let mut lx = r - 10;
        for s in p.series.iter().rev() {
            let w = 7 * s.label.len() as i32 + 30;
            lx -= w;
            let _ = Line::new(Point::new(lx, top + 10), Point::new(lx + 20, top + 10))
                .into_styled(PrimitiveStyle::with_stroke(rgb(s.color), 3))
                .draw(&mut cv);
            let _ = Text::new(&s.label, Point::new(lx + 24, top + 14), text).draw(&mut cv);
        }
    }
    encode_png(&cv)
}

fn encode_png(cv: &Canvas) -> Result<Vec<u8>, PlotError> {
    let mut buf = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut buf, cv.w, cv.h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc
            .write_header()
            .map_err(|e| PlotError::Png(e.to_string()))?;
        w.write_image_data(&cv.px)
            .map_err(|e| PlotError::Png(e.to_string()))?;
    }
    Ok(buf)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn demo() -> Vec<Panel> {
        let x: Vec<f64> = (0..600).map(|i| i as f64 * 0.1).collect();
        vec![
            Panel {
                title: "demo".into(),
                x_label: "time (s)".into(),
                y_label: "Z (um)".into(),
                series: vec![
                    Series {
                        label: "sine".into(),
                        color: ORANGE,
                        y: x.iter().map(|t| 100.0 * (t * 1.2566).sin()).collect(),
                        x: x.clone(),
                        width: 2,
                    },
                    Series {
                        label: "ramp".into(),
                        color: BLUE,
                        y: x.iter().map(|t| 2.0 * t).collect(),
                        x: x.clone(),
                        width: 1,
                    },
                ],
            },
            Panel {
                title: "second".into(),
                ..Default::default()
            },
        ]
    }

    fn fnv(b: &[u8]) -> u64 {
        b.iter().fold(0xCBF2_9CE4_8422_2325u64, |h, &x| {
            (h ^ x as u64).wrapping_mul(0x100_0000_01B3)
        })
    }

    #[test]
    fn png_is_deterministic_and_matches_the_golden_hash() {
        let a = render_png(&demo(), 800, 500).unwrap();
        let b = render_png(&demo(), 800, 500).unwrap();
        assert_eq!(a, b);
        assert_eq!(&a[1..4], b"PNG");
        let golden = include_str!("../tests/golden/demo.fnv").trim();
        let got = format!("{:016x}", fnv(&a));
        if std::env::var_os("MOCOMP_BLESS").is_some() {
            std::fs::write(
                concat!(env!("CARGO_MANIFEST_DIR"), "/tests/golden/demo.fnv"),
                &got,
            )
            .unwrap();
        } else {
            assert_eq!(
                got, golden,
                "figure drifted; rerun with MOCOMP_BLESS=1 if intended"
            );
        }
    }

    #[test]
    fn ticks_are_nice() {
        assert_eq!(ticks(0.0, 10.0, 5), vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        assert!(render_png(&[], 800, 600).is_err());
    }
}
