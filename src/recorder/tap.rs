//! [`FlightTap`]: the flight core's side of the recorder. The core calls it at each input and
//! after each call; it sends what changed (phase, setpoint, route, new status lines, the
//! vehicle's pose) to the [`RecordSink`]. Nothing here changes what the core decides.

use super::record::Record;
use super::sink::RecordSink;
use crate::autopilot::Link;
use crate::mission::Mission;
use crate::msg::{Setpoint, Severity};
use crate::time::Timestamp;
use std::time::Duration;

/// The vehicle's pose is recorded at most this often (PX4 sends it at 30-50 Hz).
const VEHICLE_PERIOD: Duration = Duration::from_millis(100);

/// What the core has recorded so far, to send only what changed.
#[derive(Debug)]
pub struct FlightTap {
    sink: RecordSink,
    /// The time of the core's latest input (outputs without a time of their own get it).
    now: Timestamp,
    phase: Option<&'static str>,
    setpoint: Option<Setpoint>,
    route: Vec<[f64; 3]>,
    /// Status lines recorded of the core's own and of the mission's, since the last drain.
    notes_seen: (usize, usize),
    vehicle_at: Option<Timestamp>,
}

impl FlightTap {
    /// A tap sending to `sink`.
    pub fn new(sink: RecordSink) -> Self {
        FlightTap {
            sink,
            now: Timestamp::ZERO,
            phase: None,
            setpoint: None,
            route: Vec::new(),
            notes_seen: (0, 0),
            vehicle_at: None,
        }
    }

    /// One input of the core, at `now`.
    pub fn input(&mut self, now: Timestamp, input: Record) {
        self.now = self.now.max(now);
        self.sink.record(now, input);
    }

    /// An output of the core, at the time of its latest input.
    pub fn output(&self, output: Record) {
        self.sink.record(self.now, output);
    }

    /// After a call into the core: what changed in the mission, the link and the core's notes.
    pub fn observe(
        &mut self,
        now: Timestamp,
        mission: &Mission,
        link: &Link,
        notes: &[(Severity, String)],
    ) {
        self.now = self.now.max(now);
        let new_notes = notes.get(self.notes_seen.0..).unwrap_or_default();
        let mission_notes = mission.notes();
        let new_mission_notes = mission_notes.get(self.notes_seen.1..).unwrap_or_default();
        for (sev, text) in new_notes.iter().chain(new_mission_notes) {
            self.output(Record::Note(*sev, text.clone()));
        }
        self.notes_seen = (notes.len(), mission_notes.len());
        let phase = mission.phase().name();
        if self.phase != Some(phase) {
            self.phase = Some(phase);
            self.output(Record::Phase(phase));
        }
        let setpoint = link.setpoint().copied();
        if setpoint != self.setpoint {
            self.setpoint = setpoint;
            self.output(Record::Setpoint(setpoint));
        }
        let route: Vec<[f64; 3]> = mission.route().iter().map(|p| [p.x, p.y, p.z]).collect();
        if route != self.route {
            self.output(Record::Route(route.clone()));
            self.route = route;
        }
        let v = link.vehicle();
        if v.position_at.is_some()
            && self
                .vehicle_at
                .is_none_or(|t| v.stamp > t && v.stamp >= t + VEHICLE_PERIOD)
        {
            self.vehicle_at = Some(v.stamp);
            self.output(Record::Vehicle(Box::new(v.clone())));
        }
    }

    /// The core's status lines were handed out: the lists start again empty.
    pub fn notes_drained(&mut self) {
        self.notes_seen = (0, 0);
    }
}
