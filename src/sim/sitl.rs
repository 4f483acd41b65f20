//! The SITL core: one world, one vehicle, one PX4 stand-in and one RPLiDAR, stepped together in
//! simulated time. Pure: the real-time server ([`super::server`]) and the lockstep harness
//! ([`super::lockstep`]) both drive this same struct, so the vehicle and world code is one.
//!
//! Frames: the world (scenario) frame is ENU; PX4's local frame has its origin at the scenario's
//! start point with the same axes (as an EKF origin at the takeoff point would), so
//! `world = local + start`.

use super::px4::{LinkId, Px4, Px4Params, Px4Sim};
use super::rplidar::DeviceOptions;
use super::scenario::Scenario;
use super::surroundings::Surroundings;
use super::vehicle::{Vehicle, VehicleParams};
use super::world::World;
use crate::time::Timestamp;
use mavlink::MavHeader;
use mavlink::dialects::common::MavMessage;
use nalgebra::Vector3;
use std::time::Duration;

pub use super::surroundings::Collision;

/// SITL settings beyond the scenario.
#[derive(Clone, Debug)]
pub struct SitlOptions {
    /// Physics step.
    pub physics_dt: Duration,
    /// PX4 parameters.
    pub px4: Px4Params,
    /// PX4 stand-in settings that are not parameters (estimator errors, origin, ...).
    pub px4_sim: Px4Sim,
    /// The lidar device.
    pub lidar: DeviceOptions,
    /// The lidar's noise stream is seeded with `seed ^ lidar_salt`. The default
    /// [`LIDAR_SALT`] is the noise every SITL figure in BENCHMARKS.md was measured (and every
    /// setting tuned) on; another salt flies the same scenario, obstacles and PX4 noise with
    /// lidar noise nothing was tuned on.
    pub lidar_salt: u64,
}

/// The default [`SitlOptions::lidar_salt`].
pub const LIDAR_SALT: u64 = 0x5eed_1da2;

impl Default for SitlOptions {
    fn default() -> Self {
        SitlOptions {
            physics_dt: Duration::from_millis(4),
            px4: Px4Params::default(),
            px4_sim: Px4Sim::default(),
            lidar: DeviceOptions::default(),
            lidar_salt: LIDAR_SALT,
        }
    }
}

/// The simulated vehicle, world and sensors. See the module doc.
pub struct Sitl {
    env: Surroundings,
    vehicle: Vehicle,
    px4: Px4,
    now: Timestamp,
    physics_dt: Duration,
    next_truth: Timestamp,
}

impl Sitl {
    /// A fresh simulation of `scenario` with its random obstacles drawn from `seed`.
    pub fn new(scenario: Scenario, seed: u64, opts: SitlOptions) -> Self {
        let mut vehicle_params = VehicleParams {
            radius_m: scenario.vehicle.radius,
            ..VehicleParams::default()
        };
        vehicle_params.max_speed_xy = scenario.vehicle.max_speed;
        let vehicle = Vehicle::new(vehicle_params, Vector3::zeros(), scenario.start.yaw);
        Sitl {
            px4: Px4::with_sim(opts.px4.clone(), opts.px4_sim.clone()),
            vehicle,
            now: Timestamp::ZERO,
            physics_dt: opts.physics_dt,
            next_truth: Timestamp::ZERO,
            env: Surroundings::new(scenario, seed, opts.lidar.clone(), opts.lidar_salt),
        }
    }

    /// Simulated time.
    pub fn now(&self) -> Timestamp {
        self.now
    }

    /// The world, the simulated A1 and the judge.
    pub fn surroundings(&self) -> &Surroundings {
        &self.env
    }

    /// The scenario.
    pub fn scenario(&self) -> &Scenario {
        self.env.scenario()
    }

    /// The world with this seed's obstacles.
    pub fn world(&self) -> &World {
        self.env.world()
    }

    /// The vehicle (PX4 local frame).
    pub fn vehicle(&self) -> &Vehicle {
        &self.vehicle
    }

    /// The true horizontal pose (PX4 local frame, ENU): the ground truth a mapper's or
    /// localizer's trajectory is scored against.
    pub fn true_pose(&self) -> crate::msg::Pose2 {
        crate::msg::Pose2 {
            x: self.vehicle.position.x,
            y: self.vehicle.position.y,
            yaw: self.vehicle.yaw,
        }
    }

    /// The PX4 stand-in.
    pub fn px4(&self) -> &Px4 {
        &self.px4
    }

    /// The target in PX4's local frame (what the companion is told to fly to).
    pub fn target_local(&self) -> [f64; 2] {
        self.env.target_local()
    }

    /// The vehicle's position in the world frame.
    pub fn position_world(&self) -> Vector3<f64> {
        let p = self.vehicle.position;
        let s = self.env.start();
        Vector3::new(p.x + s[0], p.y + s[1], p.z)
    }

    /// Horizontal distance from the vehicle to the target, metres.
    pub fn distance_to_target(&self) -> f64 {
        self.env.distance_to_target()
    }

    /// The flown track in the world frame.
    pub fn track(&self) -> &[[f64; 2]] {
        self.env.track()
    }

    /// Horizontal path length flown, metres.
    pub fn path_m(&self) -> f64 {
        self.env.path_m()
    }

    /// Collisions so far.
    pub fn collisions(&self) -> &[Collision] {
        self.env.collisions()
    }

    /// When the vehicle first came within the scenario's reach radius of the target.
    pub fn reached_at(&self) -> Option<Timestamp> {
        self.env.reached_at()
    }

    /// Whether the vehicle has been armed and is now disarmed on the ground (a flight ended).
    pub fn flight_over(&self) -> bool {
        self.env.flight_over()
    }

    /// Whether the vehicle was ever armed.
    pub fn was_armed(&self) -> bool {
        self.env.was_armed()
    }

    /// Advances physics, PX4 and the ground truth to `t` in fixed steps.
    pub fn advance_to(&mut self, t: Timestamp) {
        while self.now + self.physics_dt <= t {
            self.step_physics();
        }
    }

    fn step_physics(&mut self) {
        let dt = self.physics_dt;
        self.now += dt;
        let now = self.now;
        self.px4.update(now, &self.vehicle);
        let target = self.px4.control_target();
        self.vehicle
            .step(dt.as_secs_f64(), &target, self.px4.armed());
        let p = self.position_world();
        let v = &self.vehicle;
        let hit = self
            .env
            .observe(now, p, v.roll, v.pitch, v.yaw, self.px4.armed())
            .map(|c| format!("collision with {} at ({:.2}, {:.2})", c.obstacle, p.x, p.y));
        if let Some(what) = hit {
            self.vehicle.crashed = true;
            self.px4.crash(now, &what);
        }
        if now >= self.next_truth {
            self.next_truth = now + Duration::from_millis(500);
            let truth = super::px4::GroundTruth {
                distance_to_target_m: self.distance_to_target(),
                collisions: self.collisions().len() as u32,
                position: p,
            };
            self.px4.set_ground_truth(now, truth);
        }
    }

    /// A MAVLink message arriving at PX4 on `link`.
    pub fn px4_receive(&mut self, link: LinkId, header: MavHeader, msg: &MavMessage) {
        self.px4.handle_message(self.now, link, header, msg);
    }

    /// A frame for PX4's `link`, with its bytes for the signature check ([`super::px4::Px4::handle_frame`]).
    pub fn px4_receive_frame(&mut self, link: LinkId, frame: &crate::autopilot::wire::Frame<'_>) {
        self.px4.handle_frame(self.now, link, frame);
    }

    /// Frames a message of PX4's for `link` onto `out`, signed when the link has a key
    /// ([`super::px4::Px4::encode`]).
    pub fn px4_encode(
        &mut self,
        link: LinkId,
        header: MavHeader,
        msg: &MavMessage,
        out: &mut Vec<u8>,
    ) {
        self.px4.encode(link, header, msg, out);
    }

    /// The next MAVLink message PX4 sends, and on which link.
    pub fn px4_poll_transmit(&mut self) -> Option<(LinkId, MavMessage)> {
        self.px4.poll_transmit(self.now)
    }

    /// Request bytes from the host arriving at the lidar.
    pub fn lidar_receive(&mut self, bytes: &[u8]) {
        self.env.lidar_receive(self.now, bytes);
    }

    /// Fault injection: the lidar stops sending anything (a cable fault) while `silent`.
    pub fn lidar_set_silent(&mut self, silent: bool) {
        self.env.lidar_set_silent(silent);
    }

    /// Fault injection: the lidar goes silent for good `after_s` after the first arming.
    pub fn lidar_fails_after_arming(&mut self, after_s: f64) {
        self.env.lidar_fails_after_arming(after_s);
    }

    /// The lidar's motor line (DTR) as the host drives it.
    pub fn lidar_set_motor(&mut self, on: bool) {
        self.env.lidar_set_motor(self.now, on);
    }

    /// Bytes the lidar sends by now, sampling the world from the vehicle's pose
    /// ([`Surroundings::lidar_poll_output`]).
    pub fn lidar_poll_output(&mut self) -> Vec<u8> {
        self.env.lidar_poll_output(self.now)
    }
}

impl super::SimView for Sitl {
    fn now(&self) -> Timestamp {
        self.now
    }
    fn surroundings(&self) -> &Surroundings {
        &self.env
    }
    fn armed(&self) -> bool {
        self.px4.armed()
    }
    fn px4_estimate(&self) -> Option<Vector3<f64>> {
        Some(self.px4.estimated_position())
    }
    fn true_pose(&self) -> crate::msg::Pose2 {
        Sitl::true_pose(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::lidar_model::LidarPose;

    /// A revolution of readings from the SITL's lidar model at a fixed pose in the farm, and
    /// the number of obstacles in its world.
    fn readings(salt: u64) -> (Vec<(f32, u8)>, usize) {
        let farm = Scenario::builtin("farm").expect("built in");
        let opts = SitlOptions {
            lidar_salt: salt,
            ..SitlOptions::default()
        };
        let mut sitl = Sitl::new(farm, 3, opts);
        let pose = LidarPose {
            x: 20.0,
            y: 0.0,
            z: 2.5,
            roll: 0.0,
            pitch: 0.0,
            yaw: 0.3,
        };
        let out = (0..360)
            .map(|k| {
                let a = k as f64 * std::f64::consts::TAU / 360.0;
                sitl.env.measure_at(&pose, a)
            })
            .collect();
        (out, sitl.world().obstacles().len())
    }

    #[test]
    fn another_lidar_salt_is_other_noise_on_the_same_world() {
        let (a, n) = readings(LIDAR_SALT);
        let (again, _) = readings(LIDAR_SALT);
        let (b, m) = readings(0x1234_5678);
        assert_eq!(a, again, "the same salt, the same readings");
        assert_eq!(n, m, "the same obstacles");
        // The same returns, each with its own noise: a reading at all in the same beams
        // (dropouts and spurious returns aside) and different ranges.
        let both = a.iter().zip(&b).filter(|(x, y)| x.0 > 0.0 && y.0 > 0.0);
        let (mut same, mut differ) = (0, 0);
        for (x, y) in both {
            if (x.0 - y.0).abs() < 0.5 {
                differ += (x.0 != y.0) as usize;
                same += 1;
            }
        }
        assert!(same > 50, "{same} beams return in both");
        assert!(differ * 10 > same * 9, "{differ} of {same} differ");
    }
}
