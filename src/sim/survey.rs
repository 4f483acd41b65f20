//! The survey map a pilot's circuit would have produced: the scenario's surveyed obstacles (not
//! the random bars) rasterised into a ROS map at a given resolution. It stands in for the map
//! constructor's output when a mission is flown in the SITL without a mapping flight first.

use super::scenario::Scenario;
use crate::mapping::map_file::{Cell, MapImage};

/// Rasterises `scenario.survey_world()`: a cell is occupied when an obstacle's surface is within
/// half a cell diagonal of its centre (so a 1 cm wire still marks its cells), free otherwise.
pub fn survey_map(scenario: &Scenario, resolution: f64) -> MapImage {
    let world = scenario.survey_world();
    let (min, max) = (scenario.bounds.min, scenario.bounds.max);
    let w = ((max[0] - min[0]) / resolution).ceil().max(1.0) as u32;
    let h = ((max[1] - min[1]) / resolution).ceil().max(1.0) as u32;
    let mut img = MapImage::new(w, h, resolution, [min[0], min[1], 0.0], Cell::Free);
    let touch = resolution * std::f64::consts::FRAC_1_SQRT_2;
    for iy in 0..h as i64 {
        for ix in 0..w as i64 {
            let (x, y) = img.cell_center(ix, iy);
            if world.clearance([x, y]).0 <= touch {
                img.set(ix, iy, Cell::Occupied);
            }
        }
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn farm_survey_has_fences_but_no_bars() {
        // GIVEN the farm, whose random bars are not surveyed
        let sc = Scenario::builtin("farm").unwrap();
        let img = survey_map(&sc, 0.2);
        // THEN the start and target cells are free, some cells are occupied (fences, house)
        let start = img.world_to_cell(sc.start.x, sc.start.y).unwrap();
        let target = img.world_to_cell(sc.target.x, sc.target.y).unwrap();
        assert_eq!(img.get(start.0 as i64, start.1 as i64), Some(Cell::Free));
        assert_eq!(img.get(target.0 as i64, target.1 as i64), Some(Cell::Free));
        let occupied = img.cells.iter().filter(|c| **c == Cell::Occupied).count();
        assert!(occupied > 100, "{occupied}");
        // AND no random bar is on it: every occupied cell is near a surveyed obstacle
        let survey = sc.survey_world();
        for iy in 0..img.height as i64 {
            for ix in 0..img.width as i64 {
                if img.get(ix, iy) == Some(Cell::Occupied) {
                    let (x, y) = img.cell_center(ix, iy);
                    assert!(survey.clearance([x, y]).0 <= 0.15);
                }
            }
        }
    }
}
