//! A PNG of a planning problem: the map, its inflation, the path and the endpoints. File output
//! only; the drawing itself is a pure function of the grids.

use super::Point;
use super::grid::{CellClass, OccGrid};
use super::inflate::CostGrid;
use image::{Rgb, RgbImage};
use std::path::Path;

/// Largest side of the picture, pixels; larger maps are shown one pixel per block of cells.
const MAX_SIDE_PX: usize = 1200;

/// Draws `map` (free white, occupied black, unknown grey), the inflated border (pink), the path
/// (green polyline) and the start (blue) and goal (red). Pure.
pub fn render_plan(
    map: &OccGrid,
    cost: &CostGrid,
    path: &[Point],
    start: Point,
    goal: Point,
) -> RgbImage {
    let block = map.width.max(map.height).div_ceil(MAX_SIDE_PX).max(1);
    let (w, h) = (map.width.div_ceil(block), map.height.div_ceil(block));
    let free = cost.free_mask();
    let mut img = RgbImage::from_pixel(w as u32, h as u32, Rgb([255, 255, 255]));
    for row in 0..map.height {
        for col in 0..map.width {
            let i = row * map.width + col;
            let c = match map.cells[i] {
                CellClass::Occupied => Rgb([20, 20, 20]),
                CellClass::Unknown => Rgb([170, 170, 170]),
                CellClass::Free if !free[i] => Rgb([250, 190, 200]),
                CellClass::Free => continue,
            };
            // Image rows grow downwards, map rows upwards.
            let (px, py) = (col / block, h - 1 - row / block);
            let cur = img.get_pixel(px as u32, py as u32);
            // Occupied wins over inflation wins over free within a block.
            if cur[0] >= c[0] || c == Rgb([20, 20, 20]) {
                img.put_pixel(px as u32, py as u32, c);
            }
        }
    }
    let to_px = |p: Point| -> (f64, f64) {
        let c = map.world_to_cellf(p);
        (c[0] / block as f64, h as f64 - c[1] / block as f64)
    };
    for seg in path.windows(2) {
        let (a, b) = (to_px(seg[0]), to_px(seg[1]));
        let n = ((b.0 - a.0).hypot(b.1 - a.1).ceil() as usize).max(1) * 2;
        for k in 0..=n {
            let t = k as f64 / n as f64;
            dot(
                &mut img,
                a.0 + (b.0 - a.0) * t,
                a.1 + (b.1 - a.1) * t,
                1,
                Rgb([0, 160, 60]),
            );
        }
    }
    let (sx, sy) = to_px(start);
    dot(&mut img, sx, sy, 4, Rgb([30, 80, 220]));
    let (gx, gy) = to_px(goal);
    dot(&mut img, gx, gy, 4, Rgb([220, 30, 30]));
    img
}

fn dot(img: &mut RgbImage, x: f64, y: f64, r: i64, c: Rgb<u8>) {
    let (cx, cy) = (x.floor() as i64, y.floor() as i64);
    for dy in -r..=r {
        for dx in -r..=r {
            if dx * dx + dy * dy > r * r {
                continue;
            }
            let (px, py) = (cx + dx, cy + dy);
            if px >= 0 && py >= 0 && (px as u32) < img.width() && (py as u32) < img.height() {
                img.put_pixel(px as u32, py as u32, c);
            }
        }
    }
}

/// Writes [`render_plan`] to `path` as PNG.
pub fn write_plan_png(
    path: &Path,
    map: &OccGrid,
    cost: &CostGrid,
    route: &[Point],
    start: Point,
    goal: Point,
) -> Result<(), image::ImageError> {
    render_plan(map, cost, route, start, goal).save(path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planning::inflate::InflateOptions;

    #[test]
    fn draws_walls_inflation_and_path() {
        // GIVEN a 40 x 20 map with a wall column at x = 20
        let (w, h) = (40, 20);
        let occ: Vec<bool> = (0..w * h).map(|i| i % w == 20 && i / w < 15).collect();
        let map = OccGrid::from_occupied(w, h, 0.1, [0.0, 0.0, 0.0], &occ).unwrap();
        let cost = CostGrid::new(&map, &InflateOptions::default(), None).unwrap();
        // WHEN drawn with a path over the wall's end
        let img = render_plan(
            &map,
            &cost,
            &[[0.5, 0.5], [2.05, 1.9], [3.5, 0.5]],
            [0.5, 0.5],
            [3.5, 0.5],
        );
        // THEN the wall is black, its inflation pink, and some path pixels are green
        assert_eq!((img.width(), img.height()), (40, 20));
        assert_eq!(*img.get_pixel(20, 19), Rgb([20, 20, 20]));
        assert_eq!(*img.get_pixel(18, 19), Rgb([250, 190, 200]));
        assert!(img.pixels().any(|p| *p == Rgb([0, 160, 60])));
    }
}
