//! PNG pictures of a world and a flight: obstacles (surveyed in grey, unsurveyed in orange),
//! start and target, the flown track, the planned path, collisions, a scale bar, a title and a
//! legend of what is drawn. North is up. And the benchmarks' line charts ([`Chart`]): series on
//! linear or logarithmic axes with ticks, labels, reference lines and a legend.
//!
//! Pure `image` drawing with small helpers of our own (discs, thick lines, shapes rasterised by
//! their signed distance, a 3x5 font for the labels). [`render_image`] and [`render_chart`] are
//! pure; [`render_png`] and [`chart_png`] write the file.

use crate::sim::scenario::Scenario;
use crate::sim::world::World;
use image::{Rgb, RgbImage};
use std::path::Path;

/// Errors from [`render_png`].
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// The picture could not be encoded or written.
    #[error("{path}: cannot write PNG: {source}")]
    Write {
        /// The output path.
        path: String,
        /// What went wrong.
        #[source]
        source: image::ImageError,
    },
    /// The world's bounds are empty or not finite.
    #[error("cannot render: world bounds {min:?}..{max:?} are empty")]
    EmptyBounds {
        /// South-west corner.
        min: [f64; 2],
        /// North-east corner.
        max: [f64; 2],
    },
    /// A chart has no point it can draw (none finite, or none positive on a log axis).
    #[error("cannot plot {title:?}: no point to draw")]
    EmptyChart {
        /// The chart's title.
        title: String,
    },
}

/// What to draw on top of the world.
#[derive(Clone, Debug, PartialEq)]
pub struct RenderView {
    /// Start marker (green disc), map frame metres.
    pub start: Option<[f64; 2]>,
    /// Target marker (red ring with a cross), metres.
    pub target: Option<[f64; 2]>,
    /// The flown track (blue), metres.
    pub track: Vec<[f64; 2]>,
    /// The planned path (green), metres.
    pub planned: Option<Vec<[f64; 2]>>,
    /// Where collisions happened (magenta crosses), metres.
    pub collisions: Vec<[f64; 2]>,
    /// A line of text at the top left (for example the scenario, seed and outcome).
    pub title: Option<String>,
    /// Largest picture side, pixels (>= 64). Default 1200.
    pub max_size_px: u32,
    /// Finest scale, pixels per metre. Default 40 (4 px per decimetre).
    pub max_px_per_m: f64,
}

impl Default for RenderView {
    fn default() -> Self {
        RenderView {
            start: None,
            target: None,
            track: Vec::new(),
            planned: None,
            collisions: Vec::new(),
            title: None,
            max_size_px: 1200,
            max_px_per_m: 40.0,
        }
    }
}

impl RenderView {
    /// A view with the scenario's start and target marked.
    pub fn for_scenario(scenario: &Scenario) -> RenderView {
        RenderView {
            start: Some(scenario.start_xy()),
            target: Some(scenario.target_xy()),
            ..RenderView::default()
        }
    }
}

const BACKGROUND: Rgb<u8> = Rgb([250, 250, 244]);
const GRID: Rgb<u8> = Rgb([226, 226, 218]);
const SURVEYED: Rgb<u8> = Rgb([70, 70, 76]);
const UNSURVEYED: Rgb<u8> = Rgb([235, 110, 20]);
const TRACK: Rgb<u8> = Rgb([30, 90, 210]);
const PLANNED: Rgb<u8> = Rgb([40, 165, 70]);
const START: Rgb<u8> = Rgb([20, 160, 60]);
const TARGET: Rgb<u8> = Rgb([210, 30, 30]);
const COLLISION: Rgb<u8> = Rgb([220, 0, 200]);
const INK: Rgb<u8> = Rgb([0, 0, 0]);

/// Map-to-pixel transform: north up.
struct Canvas {
    img: RgbImage,
    min: [f64; 2],
    max_y: f64,
    ppm: f64,
}

impl Canvas {
    fn to_px(&self, p: [f64; 2]) -> [f64; 2] {
        [
            (p[0] - self.min[0]) * self.ppm,
            (self.max_y - p[1]) * self.ppm,
        ]
    }

    fn to_map(&self, px: f64, py: f64) -> [f64; 2] {
        [self.min[0] + px / self.ppm, self.max_y - py / self.ppm]
    }

    fn put(&mut self, x: i64, y: i64, c: Rgb<u8>) {
        if x >= 0 && y >= 0 && (x as u32) < self.img.width() && (y as u32) < self.img.height() {
            self.img.put_pixel(x as u32, y as u32, c);
        }
    }

    /// A filled disc of radius `r` pixels centred at pixel coordinates `c`.
    fn disc(&mut self, c: [f64; 2], r: f64, col: Rgb<u8>) {
        let (x0, x1) = ((c[0] - r).floor() as i64, (c[0] + r).ceil() as i64);
        let (y0, y1) = ((c[1] - r).floor() as i64, (c[1] + r).ceil() as i64);
        for y in y0..=y1 {
            for x in x0..=x1 {
                let dx = x as f64 + 0.5 - c[0];
                let dy = y as f64 + 0.5 - c[1];
                if dx * dx + dy * dy <= r * r {
                    self.put(x, y, col);
                }
            }
        }
    }

    /// A ring between radii `r - w` and `r` pixels.
    fn ring(&mut self, c: [f64; 2], r: f64, w: f64, col: Rgb<u8>) {
        let (x0, x1) = ((c[0] - r).floor() as i64, (c[0] + r).ceil() as i64);
        let (y0, y1) = ((c[1] - r).floor() as i64, (c[1] + r).ceil() as i64);
        for y in y0..=y1 {
            for x in x0..=x1 {
                let d = (x as f64 + 0.5 - c[0]).hypot(y as f64 + 0.5 - c[1]);
                if d <= r && d >= r - w {
                    self.put(x, y, col);
                }
            }
        }
    }

    /// A line `width` pixels wide between pixel coordinates.
    fn line(&mut self, a: [f64; 2], b: [f64; 2], width: f64, col: Rgb<u8>) {
        let len = (b[0] - a[0]).hypot(b[1] - a[1]);
        // Very long lines (points far outside the picture) are clipped by `put`; cap the work.
        let n = ((len * 2.0).ceil() as usize).clamp(1, 100_000);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            let p = [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t];
            if width <= 1.0 {
                self.put(p[0].floor() as i64, p[1].floor() as i64, col);
            } else {
                self.disc(p, width * 0.5, col);
            }
        }
    }

    fn polyline(&mut self, pts: &[[f64; 2]], width: f64, col: Rgb<u8>) {
        let px: Vec<[f64; 2]> = pts.iter().map(|&p| self.to_px(p)).collect();
        if px.len() == 1 {
            self.disc(px[0], width, col);
        }
        for w in px.windows(2) {
            self.line(w[0], w[1], width, col);
        }
    }

    fn cross(&mut self, c: [f64; 2], r: f64, width: f64, col: Rgb<u8>) {
        self.line([c[0] - r, c[1] - r], [c[0] + r, c[1] + r], width, col);
        self.line([c[0] - r, c[1] + r], [c[0] + r, c[1] - r], width, col);
    }

    /// Text in the 3x5 font, `scale` pixels per font dot, top-left at pixel `(x, y)`.
    fn text(&mut self, x: i64, y: i64, s: &str, scale: i64, col: Rgb<u8>) {
        for (along, row) in ink(s) {
            self.dot(x + along * scale, y + row * scale, scale, col);
        }
    }

    /// Text in the 3x5 font turned a quarter left (read bottom to top), its baseline's start at
    /// pixel `(x, y)`: the glyphs' tops face `x` and the string runs up from `y`.
    fn text_up(&mut self, x: i64, y: i64, s: &str, scale: i64, col: Rgb<u8>) {
        for (along, row) in ink(s) {
            self.dot(x + row * scale, y - (along + 1) * scale, scale, col);
        }
    }

    /// A `scale` x `scale` square, top-left at pixel `(x, y)`: one dot of the font.
    fn dot(&mut self, x: i64, y: i64, scale: i64, col: Rgb<u8>) {
        for dy in 0..scale {
            for dx in 0..scale {
                self.put(x + dx, y + dy, col);
            }
        }
    }
}

/// The inked dots of `s` in the 3x5 font: (dots along the line from its start, row from the
/// top). A glyph is followed by one blank column; a character without one leaves four.
fn ink(s: &str) -> Vec<(i64, i64)> {
    let mut dots = Vec::new();
    let mut at = 0;
    for ch in s.chars() {
        let Some(rows) = glyph(ch) else {
            at += 4;
            continue;
        };
        for (ry, row) in rows.iter().enumerate() {
            for (rx, bit) in row.bytes().enumerate() {
                if bit == b'1' {
                    dots.push((at + rx as i64, ry as i64));
                }
            }
        }
        at += rows[0].len() as i64 + 1;
    }
    dots
}

/// The 3x5 font: digits, capital letters (lower case is drawn as capitals) and a little
/// punctuation.
fn glyph(c: char) -> Option<[&'static str; 5]> {
    Some(match c.to_ascii_uppercase() {
        '0' => ["111", "101", "101", "101", "111"],
        '1' => ["010", "110", "010", "010", "111"],
        '2' => ["111", "001", "111", "100", "111"],
        '3' => ["111", "001", "111", "001", "111"],
        '4' => ["101", "101", "111", "001", "001"],
        '5' => ["111", "100", "111", "001", "111"],
        '6' => ["111", "100", "111", "101", "111"],
        '7' => ["111", "001", "001", "001", "001"],
        '8' => ["111", "101", "111", "101", "111"],
        '9' => ["111", "101", "111", "001", "111"],
        'A' => ["010", "101", "111", "101", "101"],
        'B' => ["110", "101", "110", "101", "110"],
        'C' => ["011", "100", "100", "100", "011"],
        'D' => ["110", "101", "101", "101", "110"],
        'E' => ["111", "100", "110", "100", "111"],
        'F' => ["111", "100", "110", "100", "100"],
        'G' => ["011", "100", "101", "101", "011"],
        'H' => ["101", "101", "111", "101", "101"],
        'I' => ["111", "010", "010", "010", "111"],
        'J' => ["001", "001", "001", "101", "010"],
        'K' => ["101", "101", "110", "101", "101"],
        'L' => ["100", "100", "100", "100", "111"],
        'M' => ["10001", "11011", "10101", "10001", "10001"],
        'N' => ["1001", "1101", "1011", "1001", "1001"],
        'O' => ["010", "101", "101", "101", "010"],
        'P' => ["110", "101", "110", "100", "100"],
        'Q' => ["010", "101", "101", "110", "011"],
        'R' => ["110", "101", "110", "101", "101"],
        'S' => ["011", "100", "010", "001", "110"],
        'T' => ["111", "010", "010", "010", "010"],
        'U' => ["101", "101", "101", "101", "111"],
        'V' => ["101", "101", "101", "101", "010"],
        'W' => ["10001", "10001", "10101", "11011", "10001"],
        'X' => ["101", "101", "010", "101", "101"],
        'Y' => ["101", "101", "010", "010", "010"],
        'Z' => ["111", "001", "010", "100", "111"],
        '.' => ["0", "0", "0", "0", "1"],
        ',' => ["00", "00", "00", "01", "10"],
        ':' => ["0", "1", "0", "1", "0"],
        '-' => ["000", "000", "111", "000", "000"],
        '+' => ["000", "010", "111", "010", "000"],
        '(' => ["01", "10", "10", "10", "01"],
        ')' => ["10", "01", "01", "01", "10"],
        '/' => ["001", "001", "010", "100", "100"],
        '%' => ["101", "001", "010", "100", "101"],
        '=' => ["000", "111", "000", "111", "000"],
        '<' => ["001", "010", "100", "010", "001"],
        '>' => ["100", "010", "001", "010", "100"],
        '*' => ["000", "101", "010", "101", "000"],
        '_' => ["000", "000", "000", "000", "111"],
        '\'' => ["1", "1", "0", "0", "0"],
        _ => return None,
    })
}

/// Pixel width of `s` in the 3x5 font at `scale`.
fn text_width(s: &str, scale: i64) -> i64 {
    s.chars()
        .map(|ch| glyph(ch).map_or(4, |g| g[0].len() as i64 + 1))
        .sum::<i64>()
        * scale
}

/// One legend entry's symbol.
#[derive(Copy, Clone)]
enum Symbol {
    Square(Rgb<u8>),
    Line(Rgb<u8>),
    Disc(Rgb<u8>),
    Ring(Rgb<u8>),
    Cross(Rgb<u8>),
}

/// The legend box, bottom right: a symbol and a label per entry.
fn legend(cv: &mut Canvas, entries: &[(Symbol, &str)]) {
    if entries.is_empty() {
        return;
    }
    let (scale, row) = (2i64, 18i64);
    let (w, h) = (cv.img.width() as i64, cv.img.height() as i64);
    let label_w = entries
        .iter()
        .map(|(_, l)| text_width(l, scale))
        .max()
        .unwrap_or(0);
    let (bw, bh) = (label_w + 44, entries.len() as i64 * row + 10);
    let (x0, y0) = ((w - bw - 8).max(0), (h - bh - 8).max(0));
    for y in y0..(y0 + bh).min(h) {
        for x in x0..(x0 + bw).min(w) {
            let edge = y == y0 || y == y0 + bh - 1 || x == x0 || x == x0 + bw - 1;
            cv.put(x, y, if edge { INK } else { BACKGROUND });
        }
    }
    for (k, (sym, label)) in entries.iter().enumerate() {
        let cy = (y0 + 5 + k as i64 * row + row / 2) as f64;
        let cx = (x0 + 18) as f64;
        match *sym {
            Symbol::Square(c) => {
                for y in (cy as i64 - 5)..=(cy as i64 + 5) {
                    for x in (cx as i64 - 5)..=(cx as i64 + 5) {
                        cv.put(x, y, c);
                    }
                }
            }
            Symbol::Line(c) => cv.line([cx - 9.0, cy], [cx + 9.0, cy], 3.0, c),
            Symbol::Disc(c) => cv.disc([cx, cy], 6.0, c),
            Symbol::Ring(c) => {
                cv.ring([cx, cy], 7.0, 2.0, c);
                cv.cross([cx, cy], 3.0, 1.5, c);
            }
            Symbol::Cross(c) => cv.cross([cx, cy], 5.0, 2.5, c),
        }
        cv.text(x0 + 36, cy as i64 - 5, label, scale, INK);
    }
}

/// Draws the world and the view into an image.
pub fn render_image(world: &World, view: &RenderView) -> Result<RgbImage, RenderError> {
    let (min, max) = (world.bounds_min(), world.bounds_max());
    let w_m = max[0] - min[0];
    let h_m = max[1] - min[1];
    if !(w_m > 0.0 && h_m > 0.0 && w_m.is_finite() && h_m.is_finite()) {
        return Err(RenderError::EmptyBounds { min, max });
    }
    let side = view.max_size_px.max(64) as f64;
    let ppm = (side / w_m).min(side / h_m).min(view.max_px_per_m.max(0.1));
    let (wp, hp) = (
        ((w_m * ppm).round() as u32).max(1),
        ((h_m * ppm).round() as u32).max(1),
    );
    let mut cv = Canvas {
        img: RgbImage::from_pixel(wp, hp, BACKGROUND),
        min,
        max_y: max[1],
        ppm,
    };

    // Grid lines every 10 m.
    let mut gx = (min[0] / 10.0).ceil() * 10.0;
    while gx <= max[0] {
        let x = cv.to_px([gx, 0.0])[0];
        cv.line([x, 0.0], [x, hp as f64], 1.0, GRID);
        gx += 10.0;
    }
    let mut gy = (min[1] / 10.0).ceil() * 10.0;
    while gy <= max[1] {
        let y = cv.to_px([0.0, gy])[1];
        cv.line([0.0, y], [wp as f64, y], 1.0, GRID);
        gy += 10.0;
    }

    // Obstacles, rasterised by signed distance; anything thinner than a pixel still shows.
    let half_px = 0.5 / ppm;
    for o in world.obstacles() {
        let col = if o.surveyed { SURVEYED } else { UNSURVEYED };
        let bb = o.shape.aabb();
        let a = cv.to_px([bb[0], bb[3]]);
        let b = cv.to_px([bb[2], bb[1]]);
        let (x0, y0) = (
            (a[0].floor() as i64 - 1).max(0),
            (a[1].floor() as i64 - 1).max(0),
        );
        let (x1, y1) = (
            (b[0].ceil() as i64 + 1).min(wp as i64 - 1),
            (b[1].ceil() as i64 + 1).min(hp as i64 - 1),
        );
        for y in y0..=y1 {
            for x in x0..=x1 {
                let p = cv.to_map(x as f64 + 0.5, y as f64 + 0.5);
                if o.shape.signed_distance(p) <= half_px {
                    cv.put(x, y, col);
                }
            }
        }
    }

    if let Some(plan) = &view.planned {
        cv.polyline(plan, 2.0, PLANNED);
    }
    cv.polyline(&view.track, 2.0, TRACK);
    if let Some(s) = view.start {
        let c = cv.to_px(s);
        cv.disc(c, 6.0, START);
    }
    if let Some(t) = view.target {
        let c = cv.to_px(t);
        cv.ring(c, 9.0, 2.5, TARGET);
        cv.cross(c, 4.0, 2.0, TARGET);
    }
    for &p in &view.collisions {
        let c = cv.to_px(p);
        cv.cross(c, 6.0, 3.0, COLLISION);
    }

    // Legend: what is on this picture.
    let mut entries: Vec<(Symbol, &str)> = Vec::new();
    if world.obstacles().iter().any(|o| o.surveyed) {
        entries.push((Symbol::Square(SURVEYED), "on the survey map"));
    }
    if world.obstacles().iter().any(|o| !o.surveyed) {
        entries.push((Symbol::Square(UNSURVEYED), "not on the map"));
    }
    if view.planned.is_some() {
        entries.push((Symbol::Line(PLANNED), "planned route"));
    }
    if !view.track.is_empty() {
        entries.push((Symbol::Line(TRACK), "flown track"));
    }
    if view.start.is_some() {
        entries.push((Symbol::Disc(START), "start"));
    }
    if view.target.is_some() {
        entries.push((Symbol::Ring(TARGET), "target"));
    }
    if !view.collisions.is_empty() {
        entries.push((Symbol::Cross(COLLISION), "collision"));
    }
    legend(&mut cv, &entries);
    if let Some(t) = &view.title {
        let tw = text_width(t, 3);
        for y in 4..30 {
            for x in 4..(tw + 16).min(wp as i64) {
                cv.put(x, y, BACKGROUND);
            }
        }
        cv.text(10, 9, t, 3, INK);
    }

    // Scale bar: a round length near a fifth of the width, bottom left.
    let target_m = w_m / 5.0;
    let len_m = [1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1000.0]
        .into_iter()
        .min_by(|a: &f64, b: &f64| {
            (a - target_m)
                .abs()
                .partial_cmp(&(b - target_m).abs())
                .unwrap_or(std::cmp::Ordering::Equal)
        })
        .unwrap_or(10.0);
    let len_px = len_m * ppm;
    let (x0, yb) = (12.0, hp as f64 - 14.0);
    cv.line([x0, yb], [x0 + len_px, yb], 3.0, INK);
    cv.line([x0, yb - 6.0], [x0, yb + 2.0], 2.0, INK);
    cv.line([x0 + len_px, yb - 6.0], [x0 + len_px, yb + 2.0], 2.0, INK);
    cv.text(
        x0 as i64 + 4,
        yb as i64 - 16,
        &format!("{}m", len_m as u32),
        2,
        INK,
    );
    Ok(cv.img)
}

/// Renders the world and the view to a PNG file.
pub fn render_png(path: &Path, world: &World, view: &RenderView) -> Result<(), RenderError> {
    let img = render_image(world, view)?;
    img.save_with_format(path, image::ImageFormat::Png)
        .map_err(|source| RenderError::Write {
            path: path.display().to_string(),
            source,
        })
}

/// A line chart of a benchmark: series of points on linear or logarithmic axes, with a title,
/// ticks and tick labels, axis labels, dashed reference lines (targets, budgets) and a legend
/// beside the plot area.
#[derive(Clone, Debug, PartialEq)]
pub struct Chart {
    /// The line of text above the plot.
    pub title: String,
    /// The horizontal axis.
    pub x: ChartAxis,
    /// The vertical axis.
    pub y: ChartAxis,
    /// The curves, drawn in order (the last on top).
    pub series: Vec<Series>,
    /// Reference lines across the plot area.
    pub guides: Vec<Guide>,
    /// Picture width, pixels (at least 320).
    pub width_px: u32,
    /// Picture height, pixels (at least 200).
    pub height_px: u32,
}

impl Chart {
    /// An empty chart of 960 x 600 pixels on linear axes.
    pub fn new(title: impl Into<String>, x_label: &str, y_label: &str) -> Chart {
        Chart {
            title: title.into(),
            x: ChartAxis::linear(x_label),
            y: ChartAxis::linear(y_label),
            series: Vec::new(),
            guides: Vec::new(),
            width_px: 960,
            height_px: 600,
        }
    }
}

/// One axis of a [`Chart`].
#[derive(Clone, Debug, PartialEq)]
pub struct ChartAxis {
    /// What the axis measures, with its unit.
    pub label: String,
    /// Logarithmic (decades); points at or below zero are left out.
    pub log: bool,
    /// The range shown; `None` fits the data (from zero on a linear axis whose data are all
    /// positive, whole decades on a log axis).
    pub range: Option<[f64; 2]>,
}

impl ChartAxis {
    /// A linear axis fitted to the data.
    pub fn linear(label: &str) -> ChartAxis {
        ChartAxis {
            label: label.into(),
            log: false,
            range: None,
        }
    }

    /// A logarithmic axis fitted to the data.
    pub fn log(label: &str) -> ChartAxis {
        ChartAxis {
            log: true,
            ..ChartAxis::linear(label)
        }
    }
}

/// One curve of a [`Chart`].
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    /// Its legend entry; `None` keeps it out of the legend (one of many alike curves).
    pub label: Option<String>,
    /// The points, `[x, y]`, joined in order; non-finite ones are left out.
    pub points: Vec<[f64; 2]>,
    /// RGB colour.
    pub colour: [u8; 3],
    /// Line width, pixels.
    pub width_px: f64,
    /// A dot at each point.
    pub markers: bool,
}

impl Series {
    /// A labelled curve 2.5 pixels wide with a dot at each point.
    pub fn new(label: impl Into<String>, points: Vec<[f64; 2]>, colour: [u8; 3]) -> Series {
        Series {
            label: Some(label.into()),
            points,
            colour,
            width_px: 2.5,
            markers: true,
        }
    }
}

/// A dashed reference line across a [`Chart`]'s plot area, in the legend under its label.
#[derive(Clone, Debug, PartialEq)]
pub struct Guide {
    /// A vertical line at `x = at`; otherwise a horizontal one at `y = at`.
    pub vertical: bool,
    /// Where, in the axis's units.
    pub at: f64,
    /// Its legend entry.
    pub label: String,
    /// RGB colour.
    pub colour: [u8; 3],
}

/// Colours for a chart's curves, told apart in print and by most colour-blind readers
/// (Okabe and Ito's palette).
pub const CHART_COLOURS: [[u8; 3]; 7] = [
    [0, 114, 178],
    [213, 94, 0],
    [0, 158, 115],
    [204, 121, 167],
    [230, 159, 0],
    [86, 180, 233],
    [0, 0, 0],
];

/// A chart axis mapped onto pixels.
#[derive(Copy, Clone, Debug)]
struct Scale {
    lo: f64,
    hi: f64,
    log: bool,
    /// The pixel of `lo` and of `hi`.
    px: [f64; 2],
}

impl Scale {
    fn at(&self, v: f64) -> f64 {
        let t = if self.log {
            (v.log10() - self.lo.log10()) / (self.hi.log10() - self.lo.log10())
        } else {
            (v - self.lo) / (self.hi - self.lo)
        };
        self.px[0] + t * (self.px[1] - self.px[0])
    }
}

/// A round step near a fifth of `span`: 1, 2 or 5 times a power of ten.
fn tick_step(span: f64) -> f64 {
    let raw = span / 5.0;
    let mag = 10f64.powf(raw.log10().floor());
    let norm = raw / mag;
    mag * if norm < 1.5 {
        1.0
    } else if norm < 3.5 {
        2.0
    } else if norm < 7.5 {
        5.0
    } else {
        10.0
    }
}

/// An axis's range: the one asked for, or fitted to the values `vs` (finite, and positive on a
/// log axis; at least one).
fn axis_range(axis: &ChartAxis, vs: &[f64]) -> [f64; 2] {
    let (min, max) = vs
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    if let Some([lo, hi]) = axis.range
        && hi > lo
        && (!axis.log || lo > 0.0)
    {
        return [lo, hi];
    }
    if axis.log {
        let (lo, hi) = (min.log10().floor(), max.log10().ceil());
        [
            10f64.powf(lo),
            10f64.powf(if hi > lo { hi } else { lo + 1.0 }),
        ]
    } else {
        let (lo, hi) = (min.min(0.0), max.max(0.0));
        let (lo, hi) = if hi > lo {
            (lo, hi)
        } else {
            (lo - 1.0, hi + 1.0)
        };
        let step = tick_step(hi - lo);
        [(lo / step).floor() * step, (hi / step).ceil() * step]
    }
}

/// The ticks of an axis over `[lo, hi]` with their labels.
fn axis_ticks(log: bool, lo: f64, hi: f64) -> Vec<(f64, String)> {
    let eps = (hi - lo).abs() * 1e-9;
    if log {
        let (d0, d1) = (lo.log10().floor() as i32, hi.log10().ceil() as i32);
        // Under three decades, 2 and 5 of each decade too.
        let mults: &[f64] = if d1 - d0 < 3 {
            &[1.0, 2.0, 5.0]
        } else {
            &[1.0]
        };
        let mut ticks = Vec::new();
        for d in d0..=d1 {
            for &m in mults {
                let v = m * 10f64.powi(d);
                if v >= lo * (1.0 - 1e-9) && v <= hi * (1.0 + 1e-9) {
                    let label = if v >= 1e6 {
                        format!("{m}E{d}")
                    } else if v >= 1.0 {
                        format!("{v:.0}")
                    } else {
                        format!("{v:.*}", (-v.log10().floor()) as usize)
                    };
                    ticks.push((v, label));
                }
            }
        }
        ticks
    } else {
        let step = tick_step(hi - lo);
        let decimals = (-step.log10().floor()).max(0.0) as usize;
        let mut v = (lo / step).ceil() * step;
        let mut ticks = Vec::new();
        while v <= hi + eps {
            // -0.0 prints as "-0".
            let t = if v.abs() < eps { 0.0 } else { v };
            ticks.push((t, format!("{t:.decimals$}")));
            v += step;
        }
        ticks
    }
}

/// The plot area of a `width` x `height` chart whose tick labels are at most `ytick_w` pixels
/// wide and whose legend is `legend_w` wide: `[left, top, right, bottom]` pixels.
fn plot_area(width: i64, height: i64, ytick_w: i64, legend_w: i64) -> [i64; 4] {
    let left = 14 + 10 + 8 + ytick_w + 6;
    let right = width - 16 - legend_w;
    [left, 44, right.max(left + 40), (height - 56).max(84)]
}

/// Draws a chart into an image.
pub fn render_chart(chart: &Chart) -> Result<RgbImage, RenderError> {
    let drawable = |axis: &ChartAxis, v: f64| v.is_finite() && (!axis.log || v > 0.0);
    let series: Vec<Vec<[f64; 2]>> = chart
        .series
        .iter()
        .map(|s| {
            s.points
                .iter()
                .copied()
                .filter(|p| drawable(&chart.x, p[0]) && drawable(&chart.y, p[1]))
                .collect()
        })
        .collect();
    let mut xs: Vec<f64> = series.iter().flatten().map(|p| p[0]).collect();
    let mut ys: Vec<f64> = series.iter().flatten().map(|p| p[1]).collect();
    if xs.is_empty() {
        return Err(RenderError::EmptyChart {
            title: chart.title.clone(),
        });
    }
    // A fitted axis shows the guides too: a target off the chart would say nothing.
    for g in &chart.guides {
        let (axis, vs) = if g.vertical {
            (&chart.x, &mut xs)
        } else {
            (&chart.y, &mut ys)
        };
        if drawable(axis, g.at) {
            vs.push(g.at);
        }
    }
    let [x0, x1] = axis_range(&chart.x, &xs);
    let [y0, y1] = axis_range(&chart.y, &ys);
    let (xticks, yticks) = (
        axis_ticks(chart.x.log, x0, x1),
        axis_ticks(chart.y.log, y0, y1),
    );
    let (w, h) = (
        chart.width_px.max(320) as i64,
        chart.height_px.max(200) as i64,
    );
    let ytick_w = yticks
        .iter()
        .map(|(_, l)| text_width(l, 2))
        .max()
        .unwrap_or(0);
    let mut entries: Vec<(Rgb<u8>, bool, &str)> = chart
        .series
        .iter()
        .filter_map(|s| Some((Rgb(s.colour), false, s.label.as_deref()?)))
        .collect();
    entries.extend(
        chart
            .guides
            .iter()
            .map(|g| (Rgb(g.colour), true, g.label.as_str())),
    );
    let legend_w = entries
        .iter()
        .map(|(_, _, l)| text_width(l, 2) + 44)
        .max()
        .unwrap_or(0);
    let [left, top, right, bottom] = plot_area(w, h, ytick_w, legend_w);
    let sx = Scale {
        lo: x0,
        hi: x1,
        log: chart.x.log,
        px: [left as f64, right as f64],
    };
    let sy = Scale {
        lo: y0,
        hi: y1,
        log: chart.y.log,
        px: [bottom as f64, top as f64],
    };
    let mut cv = Canvas {
        img: RgbImage::from_pixel(w as u32, h as u32, BACKGROUND),
        min: [0.0, 0.0],
        max_y: 0.0,
        ppm: 1.0,
    };
    // The plot area on a canvas of its own, so nothing drawn in it spills over the axes.
    let (pw, ph) = (right - left + 1, bottom - top + 1);
    let mut area = Canvas {
        img: RgbImage::from_pixel(pw as u32, ph as u32, BACKGROUND),
        min: [0.0, 0.0],
        max_y: 0.0,
        ppm: 1.0,
    };
    let (ox, oy) = (left as f64, top as f64);
    for (v, _) in &xticks {
        let x = sx.at(*v) - ox;
        area.line([x, 0.0], [x, ph as f64], 1.0, GRID);
    }
    for (v, _) in &yticks {
        let y = sy.at(*v) - oy;
        area.line([0.0, y], [pw as f64, y], 1.0, GRID);
    }
    for g in &chart.guides {
        let axis = if g.vertical { &chart.x } else { &chart.y };
        if !drawable(axis, g.at) {
            continue;
        }
        let (a, b) = if g.vertical {
            let x = sx.at(g.at) - ox;
            ([x, 0.0], [x, ph as f64])
        } else {
            let y = sy.at(g.at) - oy;
            ([0.0, y], [pw as f64, y])
        };
        dashed(&mut area, a, b, Rgb(g.colour));
    }
    for (s, pts) in chart.series.iter().zip(&series) {
        let px: Vec<[f64; 2]> = pts
            .iter()
            .map(|p| [sx.at(p[0]) - ox, sy.at(p[1]) - oy])
            .collect();
        for seg in px.windows(2) {
            area.line(seg[0], seg[1], s.width_px, Rgb(s.colour));
        }
        if s.markers || px.len() == 1 {
            for &p in &px {
                area.disc(p, s.width_px + 1.5, Rgb(s.colour));
            }
        }
    }
    image::GenericImage::copy_from(&mut cv.img, &area.img, left as u32, top as u32)
        .expect("the plot area lies inside the picture");

    // The frame, the ticks and their labels.
    let (l, t, r, b) = (left as f64, top as f64, right as f64, bottom as f64);
    for (a, z) in [
        ([l, t], [r, t]),
        ([r, t], [r, b]),
        ([r, b], [l, b]),
        ([l, b], [l, t]),
    ] {
        cv.line(a, z, 1.0, INK);
    }
    for (v, label) in &xticks {
        let x = sx.at(*v);
        cv.line([x, b], [x, b + 6.0], 1.0, INK);
        cv.text(
            x.round() as i64 - text_width(label, 2) / 2,
            bottom + 10,
            label,
            2,
            INK,
        );
    }
    for (v, label) in &yticks {
        let y = sy.at(*v);
        cv.line([l - 6.0, y], [l, y], 1.0, INK);
        cv.text(
            left - 8 - text_width(label, 2),
            y.round() as i64 - 5,
            label,
            2,
            INK,
        );
    }
    let xl = &chart.x.label;
    cv.text(
        (left + right) / 2 - text_width(xl, 2) / 2,
        bottom + 30,
        xl,
        2,
        INK,
    );
    let yl = &chart.y.label;
    cv.text_up(14, (top + bottom) / 2 + text_width(yl, 2) / 2, yl, 2, INK);
    cv.text(left, 14, &chart.title, 3, INK);

    // The legend, beside the plot area at its top.
    let (lx, row) = (right + 12, 18i64);
    for (k, (col, guide, label)) in entries.iter().enumerate() {
        let cy = (top + 4 + k as i64 * row + row / 2) as f64;
        let cx = (lx + 14) as f64;
        if *guide {
            dashed(&mut cv, [cx - 10.0, cy], [cx + 10.0, cy], *col);
        } else {
            cv.line([cx - 10.0, cy], [cx + 10.0, cy], 2.5, *col);
            cv.disc([cx, cy], 4.0, *col);
        }
        cv.text(lx + 32, cy as i64 - 5, label, 2, INK);
    }
    Ok(cv.img)
}

/// A dashed line, 2 pixels wide: 8 on, 5 off.
fn dashed(cv: &mut Canvas, a: [f64; 2], b: [f64; 2], col: Rgb<u8>) {
    let len = (b[0] - a[0]).hypot(b[1] - a[1]);
    let at = |d: f64| {
        let t = (d / len.max(1e-9)).min(1.0);
        [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t]
    };
    let mut d = 0.0;
    while d < len {
        cv.line(at(d), at(d + 8.0), 2.0, col);
        d += 13.0;
    }
}

/// Draws a chart to a PNG file.
pub fn chart_png(path: &Path, chart: &Chart) -> Result<(), RenderError> {
    render_chart(chart)?
        .save_with_format(path, image::ImageFormat::Png)
        .map_err(|source| RenderError::Write {
            path: path.display().to_string(),
            source,
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A chart of two curves on a log axis, with a guide.
    fn two_curves() -> Chart {
        let mut c = Chart::new(
            "steps/s against beams",
            "beams per revolution",
            "steps/CPU-s",
        );
        c.x = ChartAxis::log("beams per revolution");
        c.series.push(Series::new(
            "best",
            vec![[8.0, 410_000.0], [36.0, 240_000.0], [360.0, 48_000.0]],
            CHART_COLOURS[0],
        ));
        c.series.push(Series::new(
            "median",
            vec![[8.0, 380_000.0], [36.0, 220_000.0], [360.0, 45_000.0]],
            CHART_COLOURS[1],
        ));
        c.guides.push(Guide {
            vertical: false,
            at: 100_000.0,
            label: "target 100k".into(),
            colour: CHART_COLOURS[2],
        });
        c
    }

    #[test]
    fn a_chart_draws_its_curves_inside_the_plot_area_and_writes_a_png() {
        let chart = two_curves();
        let img = render_chart(&chart).unwrap();
        assert_eq!(img.dimensions(), (960, 600));
        // The plot area as the layout placed it: the frame is ink, the curves inside it.
        let ytick_w = axis_ticks(false, 0.0, 500_000.0)
            .iter()
            .map(|(_, l)| text_width(l, 2))
            .max()
            .unwrap();
        let legend_w = text_width("target 100k", 2) + 44;
        let [l, t, r, b] = plot_area(960, 600, ytick_w, legend_w);
        assert_eq!(*img.get_pixel(l as u32, t as u32), INK);
        assert_eq!(*img.get_pixel(r as u32, b as u32), INK);
        let inside =
            |x: u32, y: u32| (x as i64) > l && (x as i64) < r && (y as i64) > t && (y as i64) < b;
        let mut drawn = [0usize; 3];
        for (x, y, p) in img.enumerate_pixels() {
            for (k, c) in CHART_COLOURS[..3].iter().enumerate() {
                if *p == Rgb(*c) && inside(x, y) {
                    drawn[k] += 1;
                }
            }
        }
        assert!(drawn.iter().all(|&n| n > 100), "{drawn:?}");
        // Tick labels under the plot area and left of it.
        let ink = |x0: i64, x1: i64, y0: i64, y1: i64| {
            (y0..y1).any(|y| (x0..x1).any(|x| *img.get_pixel(x as u32, y as u32) == INK))
        };
        assert!(ink(l, r, b + 8, b + 22), "x tick labels");
        assert!(ink(14, l - 6, t, b), "y tick labels and label");
        // The PNG on disk reads back as the same picture.
        let dir = std::env::temp_dir().join(format!("relax-chart-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("chart.png");
        chart_png(&path, &chart).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        assert_eq!(image::open(&path).unwrap().to_rgb8(), img);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_curve_outside_a_fixed_range_stays_inside_the_frame() {
        let mut chart = two_curves();
        chart.y.range = Some([0.0, 100_000.0]);
        chart.guides.clear();
        let img = render_chart(&chart).unwrap();
        let ytick_w = axis_ticks(false, 0.0, 100_000.0)
            .iter()
            .map(|(_, l)| text_width(l, 2))
            .max()
            .unwrap();
        let [l, t, r, b] = plot_area(960, 600, ytick_w, text_width("median", 2) + 44);
        for (x, y, p) in img.enumerate_pixels() {
            let (x, y) = (x as i64, y as i64);
            let in_legend = x > r;
            if *p == Rgb(CHART_COLOURS[0]) && !in_legend {
                assert!(x >= l && x <= r && y >= t && y <= b, "({x}, {y}) outside");
            }
        }
    }

    #[test]
    fn ticks_are_round_and_log_axes_leave_out_what_they_cannot_show() {
        let lin: Vec<String> = axis_ticks(false, 0.0, 100.0)
            .into_iter()
            .map(|t| t.1)
            .collect();
        assert_eq!(lin, ["0", "20", "40", "60", "80", "100"]);
        let small: Vec<String> = axis_ticks(false, 0.0, 0.5)
            .into_iter()
            .map(|t| t.1)
            .collect();
        assert_eq!(small, ["0.0", "0.1", "0.2", "0.3", "0.4", "0.5"]);
        let log: Vec<String> = axis_ticks(true, 0.1, 10.0)
            .into_iter()
            .map(|t| t.1)
            .collect();
        assert_eq!(log, ["0.1", "0.2", "0.5", "1", "2", "5", "10"]);
        assert_eq!(
            axis_range(&ChartAxis::log(""), &[3.0, 420.0]),
            [1.0, 1000.0]
        );
        assert_eq!(
            axis_range(&ChartAxis::linear(""), &[3.0, 87.0]),
            [0.0, 100.0]
        );
        // A log axis drops the points at zero; with none left there is nothing to plot.
        let mut chart = Chart::new("empty", "x", "y");
        chart.x = ChartAxis::log("x");
        chart
            .series
            .push(Series::new("zero", vec![[0.0, 1.0]], CHART_COLOURS[0]));
        let e = render_chart(&chart).unwrap_err();
        assert!(e.to_string().contains("empty"), "{e}");
        chart.series[0].points.push([2.0, 1.0]);
        assert!(render_chart(&chart).is_ok());
    }

    #[test]
    fn renders_the_farm_to_png() {
        let farm = Scenario::builtin("farm").unwrap();
        let world = farm.world(3);
        let mut view = RenderView::for_scenario(&farm);
        view.track = vec![
            [0.0, 0.0],
            [6.0, 0.0],
            [21.0, 7.0],
            [36.0, -7.0],
            [51.0, 5.0],
            [66.0, 0.0],
            [72.0, 0.0],
        ];
        view.planned = Some(view.track.clone());
        view.collisions = vec![[30.0, 0.0]];
        view.title = Some("farm seed 3: reached in 71 s, 81 m flown".into());
        let img = render_image(&world, &view).unwrap();
        assert!(img.width() <= 1200 && img.height() <= 1200);
        // The legend's frame at the bottom right, the title's ink at the top left; a letter of
        // the font is not blank.
        let (w, h) = img.dimensions();
        assert_eq!(*img.get_pixel(w - 9, h - 9), INK);
        assert!((9..30).any(|y| (10..300).any(|x| *img.get_pixel(x, y) == INK)));
        assert!(('a'..='z').all(|c| glyph(c).is_some_and(|g| g.concat().contains('1'))));
        assert_eq!(img.width(), 1200, "the longer side fills the cap");
        // Unsurveyed bars show in their own colour, surveyed obstacles in theirs.
        let count = |c: Rgb<u8>| img.pixels().filter(|p| **p == c).count();
        assert!(count(UNSURVEYED) > 50, "bars visible");
        assert!(count(SURVEYED) > 1000, "house, fences");
        assert!(count(TRACK) > 500 && count(TARGET) > 20 && count(COLLISION) > 10);
        let dir = std::env::temp_dir().join(format!("relax-render-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("farm.png");
        render_png(&path, &world, &view).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        let back = image::open(&path).unwrap().to_rgb8();
        assert_eq!(back.dimensions(), img.dimensions());
        if let Some(keep) = std::env::var_os("RELAX_KEEP_RENDER") {
            std::fs::copy(&path, keep).ok();
        }
        std::fs::remove_dir_all(&dir).ok();
        // Errors name the path.
        let e = render_png(Path::new("/nonexistent/dir/x.png"), &world, &view).unwrap_err();
        assert!(e.to_string().contains("/nonexistent/dir/x.png"));
    }

    #[test]
    fn a_one_centimetre_wire_still_shows() {
        use crate::sim::world::{Obstacle, ObstacleKind, Shape};
        let w = World::new(
            [0.0, 0.0],
            [100.0, 100.0],
            vec![Obstacle {
                name: "wire".into(),
                kind: ObstacleKind::Wire,
                shape: Shape::Bar {
                    a: [10.0, 50.0],
                    b: [90.0, 50.0],
                    radius: 0.005,
                },
                top: 10.0,
                surveyed: false,
            }],
        );
        let img = render_image(&w, &RenderView::default()).unwrap();
        let n = img.pixels().filter(|p| **p == UNSURVEYED).count();
        assert!(n >= 900, "{n} pixels");
    }
}
