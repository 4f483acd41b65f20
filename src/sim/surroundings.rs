//! What a simulated vehicle flies in: the scenario's world, the simulated A1 that sees it from
//! the vehicle's pose, and the judge that scores the flight against the truth (track, path,
//! collisions, where it touched down). Any vehicle can be followed: the stand-in's physics
//! ([`super::sitl::Sitl`]) or the real PX4's SIH ([`super::firmware`]), which report the true
//! pose with [`Surroundings::observe`].
//!
//! Frames: the world (scenario) frame is ENU; positions handed in are world positions.

use super::lidar_model::{LidarModel, LidarPose};
use super::rplidar::{DeviceOptions, RangeSource, RplidarDevice};
use super::scenario::Scenario;
use super::world::World;
use crate::time::Timestamp;
use nalgebra::Vector3;
use serde::Serialize;

/// Height of the A1's scan plane above the vehicle's ground contact, metres: the A1 on the top
/// plate of a small quadrotor on its legs. At height 0 a tilt of a hair's breadth would send
/// every beam on the low side into the ground at once (SIH's truth is never exactly level).
pub const LIDAR_HEIGHT_M: f64 = 0.15;

/// A collision of the vehicle's body with an obstacle.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Collision {
    /// Simulated time, seconds.
    pub t_s: f64,
    /// World position, metres.
    pub at: [f64; 2],
    /// The obstacle's name.
    pub obstacle: String,
    /// Whether the obstacle was on the survey map.
    pub surveyed: bool,
}

/// The world, the simulated A1 and the judge.
pub struct Surroundings {
    scenario: Scenario,
    world: World,
    lidar: RplidarDevice,
    model: LidarModel,
    start: [f64; 2],
    /// The vehicle's true pose in the world frame, as last observed.
    pose: LidarPose,
    /// Where the lidar samples the world from: the pose, or a pose between observations
    /// ([`Surroundings::place_lidar`]).
    lidar_pose: LidarPose,
    track: Vec<[f64; 2]>,
    path_m: f64,
    collisions: Vec<Collision>,
    reached_at: Option<Timestamp>,
    armed: bool,
    was_armed: bool,
    armed_at: Option<Timestamp>,
    touchdown: Option<[f64; 2]>,
    /// Fault injection: the lidar goes silent this long after the first arming, seconds.
    lidar_fails_after_s: Option<f64>,
}

struct WorldRanges<'a> {
    world: &'a World,
    model: &'a mut LidarModel,
    pose: LidarPose,
}

impl RangeSource for WorldRanges<'_> {
    fn measure(&mut self, _t: Timestamp, angle_ccw_rad: f64) -> (f32, u8) {
        self.model.measure(self.world, &self.pose, angle_ccw_rad)
    }
}

impl Surroundings {
    /// `scenario` with its random obstacles drawn from `seed`; the A1's noise is seeded with
    /// `seed ^ lidar_salt`.
    pub fn new(scenario: Scenario, seed: u64, lidar: DeviceOptions, lidar_salt: u64) -> Self {
        let world = scenario.world(seed);
        let start = [scenario.start.x, scenario.start.y];
        let model = LidarModel::new(scenario.lidar.clone(), seed ^ lidar_salt);
        Surroundings {
            lidar: RplidarDevice::new(lidar),
            model,
            world,
            start,
            pose: LidarPose {
                x: start[0],
                y: start[1],
                z: 0.0,
                roll: 0.0,
                pitch: 0.0,
                yaw: scenario.start.yaw,
            },
            lidar_pose: LidarPose {
                x: start[0],
                y: start[1],
                z: LIDAR_HEIGHT_M,
                roll: 0.0,
                pitch: 0.0,
                yaw: scenario.start.yaw,
            },
            track: vec![start],
            path_m: 0.0,
            collisions: Vec::new(),
            reached_at: None,
            armed: false,
            was_armed: false,
            armed_at: None,
            touchdown: None,
            lidar_fails_after_s: None,
            scenario,
        }
    }

    /// The vehicle's true state at `now`: its world position, attitude (FLU roll and pitch,
    /// ENU yaw) and whether it is armed. Scores the flight; returns the collision when this is
    /// the first one (a flight ends at its first).
    pub fn observe(
        &mut self,
        now: Timestamp,
        p: Vector3<f64>,
        roll: f64,
        pitch: f64,
        yaw: f64,
        armed: bool,
    ) -> Option<&Collision> {
        let step = (p.x - self.pose.x).hypot(p.y - self.pose.y);
        self.pose = LidarPose {
            x: p.x,
            y: p.y,
            z: p.z,
            roll,
            pitch,
            yaw,
        };
        self.lidar_pose = LidarPose {
            z: p.z + LIDAR_HEIGHT_M,
            ..self.pose
        };
        if step > 0.0 {
            self.path_m += step;
            let last = self.track.last().copied().unwrap_or([p.x, p.y]);
            if (p.x - last[0]).hypot(p.y - last[1]) >= 0.1 {
                self.track.push([p.x, p.y]);
            }
        }
        if self.armed && !armed && self.touchdown.is_none() {
            self.touchdown = Some([p.x, p.y]);
        }
        self.armed = armed;
        self.was_armed |= armed;
        if armed && self.armed_at.is_none() {
            self.armed_at = Some(now);
        }
        if self.reached_at.is_none() && self.distance_to_target() <= self.scenario.reach_radius {
            self.reached_at = Some(now);
        }
        if !self.collisions.is_empty() {
            return None;
        }
        let idx = self
            .world
            .collision([p.x, p.y], self.scenario.vehicle.radius)?;
        let ob = &self.world.obstacles()[idx];
        self.collisions.push(Collision {
            t_s: now.as_secs_f64(),
            at: [p.x, p.y],
            obstacle: ob.name.clone(),
            surveyed: ob.surveyed,
        });
        self.collisions.last()
    }

    /// Moves the lidar's viewpoint alone (`pose` is the vehicle's, as in [`Self::observe`]) (the vehicle's pose between two observations of a
    /// truth that comes slower than the lidar samples); the judge is not touched.
    pub fn place_lidar(&mut self, pose: LidarPose) {
        self.lidar_pose = LidarPose {
            z: pose.z + LIDAR_HEIGHT_M,
            ..pose
        };
    }

    /// The scenario.
    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    /// The world with this seed's obstacles.
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The start point (PX4's local origin) in the world frame.
    pub fn start(&self) -> [f64; 2] {
        self.start
    }

    /// The target in PX4's local frame (what the companion is told to fly to).
    pub fn target_local(&self) -> [f64; 2] {
        [
            self.scenario.target.x - self.start[0],
            self.scenario.target.y - self.start[1],
        ]
    }

    /// The vehicle's position in the world frame, as last observed.
    pub fn position_world(&self) -> Vector3<f64> {
        Vector3::new(self.pose.x, self.pose.y, self.pose.z)
    }

    /// The vehicle's heading as last observed, radians counter-clockwise from east.
    pub fn yaw(&self) -> f64 {
        self.pose.yaw
    }

    /// Horizontal distance from the vehicle to the target, metres.
    pub fn distance_to_target(&self) -> f64 {
        (self.pose.x - self.scenario.target.x).hypot(self.pose.y - self.scenario.target.y)
    }

    /// The flown track in the world frame.
    pub fn track(&self) -> &[[f64; 2]] {
        &self.track
    }

    /// Horizontal path length flown, metres.
    pub fn path_m(&self) -> f64 {
        self.path_m
    }

    /// The smallest distance from the vehicle's edge to an obstacle along the track, metres
    /// (negative: it overlapped one); infinite in a world without obstacles.
    pub fn least_clearance_m(&self) -> f64 {
        let radius = self.scenario.vehicle.radius;
        self.track
            .iter()
            .map(|p| self.world.clearance(*p).0 - radius)
            .fold(f64::INFINITY, f64::min)
    }

    /// Collisions so far.
    pub fn collisions(&self) -> &[Collision] {
        &self.collisions
    }

    /// When the vehicle first came within the scenario's reach radius of the target.
    pub fn reached_at(&self) -> Option<Timestamp> {
        self.reached_at
    }

    /// Where the vehicle was when it first disarmed after arming (world frame).
    pub fn touchdown(&self) -> Option<[f64; 2]> {
        self.touchdown
    }

    /// How far from the target it touched down, metres.
    pub fn touchdown_distance_m(&self) -> Option<f64> {
        let t = &self.scenario.target;
        self.touchdown.map(|p| (p[0] - t.x).hypot(p[1] - t.y))
    }

    /// Whether the vehicle has been armed and is now disarmed (a flight ended).
    pub fn flight_over(&self) -> bool {
        self.was_armed && !self.armed
    }

    /// Whether the vehicle was ever armed.
    pub fn was_armed(&self) -> bool {
        self.was_armed
    }

    /// Whether it is armed now.
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// Request bytes from the host arriving at the lidar.
    pub fn lidar_receive(&mut self, now: Timestamp, bytes: &[u8]) {
        self.lidar.handle_bytes(now, bytes);
    }

    /// Fault injection: the lidar stops sending anything (a cable fault) while `silent`.
    pub fn lidar_set_silent(&mut self, silent: bool) {
        self.lidar.set_silent(silent);
    }

    /// Fault injection: the lidar goes silent for good `after_s` seconds after the vehicle
    /// first armed (a cable that shakes loose in flight).
    pub fn lidar_fails_after_arming(&mut self, after_s: f64) {
        self.lidar_fails_after_s = Some(after_s);
    }

    /// The lidar's motor line (DTR) as the host drives it.
    pub fn lidar_set_motor(&mut self, now: Timestamp, on: bool) {
        self.lidar.set_motor(now, on);
    }

    /// Bytes the lidar sends by `now`, sampling the world from the lidar's pose: the vehicle's,
    /// moved and turned by the scenario's `[lidar] mount`.
    pub fn lidar_poll_output(&mut self, now: Timestamp) -> Vec<u8> {
        /// The world as a turned or upside-down A1 sees it: the device asks at an angle in its
        /// own frame, the beam leaves at the body bearing the mount gives that angle.
        struct Mounted<'a> {
            ranges: WorldRanges<'a>,
            mount: crate::frames::LidarMount,
        }
        impl RangeSource for Mounted<'_> {
            fn measure(&mut self, t: Timestamp, angle_ccw_rad: f64) -> (f32, u8) {
                let bearing = self.mount.beam_bearing_of_sensor_ccw(angle_ccw_rad);
                self.ranges.measure(t, bearing)
            }
        }
        if let (Some(after), Some(at)) = (self.lidar_fails_after_s, self.armed_at)
            && now.secs_since(at) >= after
        {
            self.lidar.set_silent(true);
        }
        let pose = self.lidar_pose;
        let mount = self.scenario.lidar.mount;
        if mount.is_identity() {
            let mut src = WorldRanges {
                world: &self.world,
                model: &mut self.model,
                pose,
            };
            return self.lidar.poll_output(now, &mut src);
        }
        let [x_m, y_m] = mount.offset_m();
        let mut src = Mounted {
            ranges: WorldRanges {
                world: &self.world,
                model: &mut self.model,
                pose: pose.offset_in_body(x_m, y_m),
            },
            mount,
        };
        self.lidar.poll_output(now, &mut src)
    }

    /// One reading of the lidar model at `pose` (for tests of the noise streams).
    pub fn measure_at(&mut self, pose: &LidarPose, angle_ccw_rad: f64) -> (f32, u8) {
        self.model.measure(&self.world, pose, angle_ccw_rad)
    }
}
