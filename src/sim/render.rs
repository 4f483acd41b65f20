//! PNG pictures of a world and a flight: obstacles (surveyed in grey, unsurveyed in orange),
//! start and target, the flown track, the planned path, collisions, a scale bar, a title and a
//! legend of what is drawn. North is up.
//!
//! Pure `image` drawing with small helpers of our own (discs, thick lines, shapes rasterised by
//! their signed distance, a 3x5 font for the labels). [`render_image`] is pure;
//! [`render_png`] writes the file.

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
        let mut cx = x;
        for ch in s.chars() {
            let Some(rows) = glyph(ch) else {
                cx += 4 * scale;
                continue;
            };
            let w = rows[0].len() as i64;
            for (ry, row) in rows.iter().enumerate() {
                for (rx, bit) in row.bytes().enumerate() {
                    if bit == b'1' {
                        for dy in 0..scale {
                            for dx in 0..scale {
                                self.put(
                                    cx + rx as i64 * scale + dx,
                                    y + ry as i64 * scale + dy,
                                    col,
                                );
                            }
                        }
                    }
                }
            }
            cx += (w + 1) * scale;
        }
    }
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

#[cfg(test)]
mod tests {
    use super::*;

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
