//! Protocol-level tests of the RPLiDAR stack: decoders under garbage (proptest), express angle
//! reconstruction against a known sweep, and the host session against the simulated A1 in
//! lockstep on a simulated clock.

use proptest::prelude::*;
use relax::lidar::codec::{
    CABINS, Cabin, Descriptor, ExpressCapsule, RequestDecoder, Response, ResponseDecoder, ScanNode,
};
use relax::lidar::{LidarEvent, LidarOptions, LidarSession, LidarState, ScanAssembler, ScanMode};
use relax::msg::Scan;
use relax::sim::rplidar::{DeviceOptions, RangeSource, RplidarDevice};
use relax::time::Timestamp;
use std::time::Duration;

fn nodes_strategy() -> impl Strategy<Value = Vec<ScanNode>> {
    prop::collection::vec(
        (any::<bool>(), 0u8..64, 0u16..(360 * 64), any::<u16>()).prop_map(|(s, q, a, d)| {
            ScanNode {
                start: s,
                quality: q,
                angle_q6: a,
                distance_q2: d,
            }
        }),
        20..200,
    )
}

fn decode_nodes(d: &mut ResponseDecoder) -> Vec<ScanNode> {
    std::iter::from_fn(|| d.next())
        .filter_map(|r| match r {
            Response::ScanNode(n) => Some(n),
            _ => None,
        })
        .collect()
}

/// Longest prefix of valid records that a misaligned decoder may consume while resyncing.
const RESYNC_BUDGET: usize = 8;

proptest! {
    // Deterministic: a fixed seed, and no regression files written.
    #![proptest_config(ProptestConfig {
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x5EED_0001),
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn garbage_never_panics_either_decoder(garbage in prop::collection::vec(any::<u8>(), 0..2000),
                                           split in 1usize..64) {
        let mut r = ResponseDecoder::new();
        let mut q = RequestDecoder::new();
        for c in garbage.chunks(split) {
            r.push(c);
            q.push(c);
            while r.next().is_some() {}
            while q.next().is_some() {}
        }
        prop_assert_eq!(r.stats().bytes, garbage.len() as u64);
    }

    #[test]
    fn node_stream_recovers_after_garbage(garbage in prop::collection::vec(any::<u8>(), 0..300),
                                          nodes in nodes_strategy(),
                                          split in 1usize..40) {
        let mut d = ResponseDecoder::new();
        let mut bytes = Vec::new();
        Descriptor::SCAN.encode(&mut bytes);
        bytes.extend_from_slice(&garbage);
        for n in &nodes {
            n.encode(&mut bytes);
        }
        for c in bytes.chunks(split) {
            d.push(c);
        }
        let got = decode_nodes(&mut d);
        // Everything but a bounded prefix of the valid stream comes back, in order.
        let tail = &nodes[RESYNC_BUDGET.min(nodes.len())..];
        prop_assert!(got.ends_with(tail), "{} of {} nodes recovered: {:?}", got.len(), nodes.len(), &got);
    }

    #[test]
    fn capsule_stream_recovers_after_garbage(garbage in prop::collection::vec(any::<u8>(), 0..400),
                                             seed in any::<u64>()) {
        let caps: Vec<ExpressCapsule> = (0..12u64).map(|i| {
            let mut cabins = [Cabin::default(); CABINS];
            for (j, c) in cabins.iter_mut().enumerate() {
                let v = seed.wrapping_mul(31).wrapping_add(i * 97 + j as u64);
                c.distance_mm = [(v % 16384) as u16, ((v >> 14) % 16384) as u16];
                c.d_theta_q3 = [(v % 64) as u8, ((v >> 6) % 64) as u8];
            }
            ExpressCapsule { start: i == 0, start_angle_q6: (i * 1000 % 23040) as u16, cabins }
        }).collect();
        let mut bytes = Vec::new();
        Descriptor::EXPRESS.encode(&mut bytes);
        bytes.extend_from_slice(&garbage);
        for c in &caps {
            c.encode(&mut bytes);
        }
        let mut d = ResponseDecoder::new();
        d.push(&bytes);
        let got: Vec<ExpressCapsule> = std::iter::from_fn(|| d.next())
            .filter_map(|r| match r { Response::ExpressCapsule(c) => Some(c), _ => None })
            .collect();
        // A false capsule inside garbage needs a matching 8-bit checksum and two nibbles: at most
        // it eats into the first real capsule.
        prop_assert!(got.ends_with(&caps[1..]), "{} of {} capsules", got.len(), caps.len());
    }

    #[test]
    fn nodes_round_trip(nodes in nodes_strategy()) {
        let mut bytes = Vec::new();
        Descriptor::SCAN.encode(&mut bytes);
        for n in &nodes {
            n.encode(&mut bytes);
        }
        let mut d = ResponseDecoder::new();
        d.push(&bytes);
        prop_assert_eq!(decode_nodes(&mut d), nodes);
    }
}

/// Express capsules from a known sweep (head angle 7° + 0.4°/sample, dθ pattern) decode back to
/// the sweep's angles.
#[test]
fn express_angle_reconstruction_matches_a_known_sweep() {
    let step = 0.4; // degrees per sample
    let n = (CABINS * 2) as f64;
    let mut a = ScanAssembler::new();
    let mut scans = Vec::new();
    let mut expected = Vec::new();
    for c in 0..100u64 {
        let start = (7.0 + c as f64 * n * step) % 360.0;
        let mut cabins = [Cabin::default(); CABINS];
        for (i, cab) in cabins.iter_mut().enumerate() {
            for j in 0..2 {
                let k = (2 * i + j) as u64;
                let dq3 = ((c + k) % 24) as u8;
                cab.d_theta_q3[j] = dq3;
                cab.distance_mm[j] = 1000 + (k as u16) * 10;
                let true_angle = (start + k as f64 * step - dq3 as f64 / 8.0).rem_euclid(360.0);
                expected.push(true_angle);
            }
        }
        let cap = ExpressCapsule {
            start: c == 0,
            start_angle_q6: (start * 64.0).round() as u16,
            cabins,
        };
        if let Some(s) = a.push_capsule(Timestamp(c * 8000), cap) {
            scans.push(s);
        }
    }
    assert!(scans.len() >= 2);
    // The first revolution starts where the nominal angle wraps: find it in `expected`.
    let first = &scans[0];
    let nominal_wrap = ((360.0 - 7.0) / step).ceil() as usize; // sample index with nominal ≥ 360
    for (i, smp) in first.samples.iter().enumerate() {
        let want = relax::frames::lidar_cw_deg_to_ccw_rad(expected[nominal_wrap + i]);
        let err = (smp.angle_rad as f64 - want).abs();
        let err = err.min(std::f64::consts::TAU - err);
        // Start angles are quantised to 1/64°.
        assert!(
            err.to_degrees() < 0.02,
            "sample {i}: err {}°",
            err.to_degrees()
        );
    }
    assert_eq!(first.samples.len(), 900);
}

/// A world that is a circle of 3 m around the sensor.
struct Circle3m;
impl RangeSource for Circle3m {
    fn measure(&mut self, _t: Timestamp, _angle: f64) -> (f32, u8) {
        (3.0, 47)
    }
}

/// Session and device wired back to back on a simulated clock.
struct Lockstep {
    now: Timestamp,
    session: LidarSession,
    device: RplidarDevice,
    scans: Vec<Scan>,
    events: Vec<(Timestamp, LidarEvent)>,
    /// Device output is lost while this is set (a cable pulled).
    cut_until: Option<Timestamp>,
    /// Longest step between reads (a USB adapter delivers in chunks of its latency timer).
    step: Duration,
}

impl Lockstep {
    fn new(opts: LidarOptions, dev: DeviceOptions) -> Self {
        let mut l = Lockstep {
            now: Timestamp(0),
            session: LidarSession::new(opts),
            device: RplidarDevice::new(dev),
            scans: Vec::new(),
            events: Vec::new(),
            cut_until: None,
            step: Duration::from_millis(1),
        };
        l.session.start(l.now);
        l
    }

    fn drain(&mut self) {
        while let Some(b) = self.session.poll_transmit() {
            self.device.handle_bytes(self.now, &b);
        }
        while let Some(m) = self.session.poll_motor() {
            self.device.set_motor(self.now, m);
        }
        while let Some(s) = self.session.poll_scan() {
            self.scans.push(s);
        }
        while let Some(e) = self.session.poll_event() {
            self.events.push((self.now, e));
        }
    }

    /// Runs for `d`, in steps of at most `self.step` (a serial driver's read granularity).
    fn run_for(&mut self, d: Duration) {
        let end = self.now + d;
        let mut next_read = self.now;
        self.drain();
        while self.now < end {
            // The device is driven by time alone; the host reads it every `step`.
            let next = relax::time::earliest(self.session.poll_timeout(), Some(next_read))
                .unwrap_or(end)
                .max(self.now + Duration::from_micros(1));
            self.now = next.min(end);
            let read_due = self.now >= next_read;
            if read_due {
                next_read = self.now + self.step;
            }
            let bytes = if read_due {
                self.device.poll_output(self.now, &mut Circle3m)
            } else {
                Vec::new()
            };
            let cut = self.cut_until.is_some_and(|u| self.now < u);
            if !bytes.is_empty() && !cut {
                self.session.handle_bytes(self.now, &bytes);
            }
            if self.session.poll_timeout().is_some_and(|t| t <= self.now) {
                self.session.handle_timeout(self.now);
            }
            self.drain();
        }
    }
}

fn check_scans(scans: &[Scan], samples: std::ops::RangeInclusive<usize>) {
    assert!(scans.len() >= 3, "{} scans", scans.len());
    for s in scans {
        assert!(
            samples.contains(&s.samples.len()),
            "{} samples",
            s.samples.len()
        );
        for smp in &s.samples {
            assert!((smp.range_m - 3.0).abs() < 0.003, "range {}", smp.range_m);
            assert!((0.0..std::f32::consts::TAU).contains(&smp.angle_rad));
        }
        // Offsets grow through the revolution, which lasts about 1 / 5.5 s.
        assert!(
            s.samples
                .windows(2)
                .all(|w| w[0].offset_us <= w[1].offset_us)
        );
        let last = s.samples.last().map_or(0, |x| x.offset_us);
        assert!(
            (170_000..=190_000).contains(&last),
            "revolution took {last} µs"
        );
    }
    // Revolution rate from the stamps.
    let span = scans.last().unwrap().stamp.secs_since(scans[0].stamp); // len >= 3 checked
    let hz = (scans.len() - 1) as f64 / span;
    assert!((hz - 5.5).abs() < 0.1, "{hz} Hz");
}

#[test]
fn lockstep_standard_scan_of_a_3m_circle() {
    let mut l = Lockstep::new(LidarOptions::default(), DeviceOptions::default());
    l.run_for(Duration::from_secs(3));
    assert_eq!(l.session.status().state, LidarState::Scanning);
    let info = l.session.status().info.expect("GET_INFO answered");
    assert_eq!(
        (info.model, info.firmware, info.hardware),
        (0x18, (1, 29), 7)
    );
    // 2000 samples/s at 5.5 Hz: about 364 per revolution.
    check_scans(&l.scans, 355..=372);
    let st = l.session.status().decode;
    assert_eq!(
        st.bad_check_bit + st.bad_start_flags + st.junk_bytes,
        0,
        "{st:?}"
    );
}

#[test]
fn lockstep_express_scan_of_a_3m_circle() {
    let opts = LidarOptions {
        mode: ScanMode::Express,
        ..Default::default()
    };
    let mut l = Lockstep::new(opts, DeviceOptions::default());
    l.run_for(Duration::from_secs(3));
    assert!(
        l.events
            .iter()
            .any(|(_, e)| *e == LidarEvent::ScanStarted(ScanMode::Express))
    );
    // 4000 samples/s at 5.5 Hz: about 727 per revolution.
    check_scans(&l.scans, 715..=740);
}

#[test]
fn lockstep_motor_is_switched_and_spinup_is_waited_for() {
    let dev = DeviceOptions {
        motor_on: false,
        spinup_ms: 1500,
        ..Default::default()
    };
    let mut l = Lockstep::new(LidarOptions::default(), dev);
    l.run_for(Duration::from_secs(4));
    // No restart needed: the first-data timeout (3 s) covers the spin-up.
    assert!(
        !l.events
            .iter()
            .any(|(_, e)| matches!(e, LidarEvent::Restarting { .. })),
        "{:?}",
        l.events
    );
    assert!(l.scans.len() >= 5);
}

#[test]
fn lockstep_stall_restarts_and_scans_again() {
    let mut l = Lockstep::new(LidarOptions::default(), DeviceOptions::default());
    l.run_for(Duration::from_secs(2));
    let before = l.scans.len();
    assert!(before >= 3);
    // The device stops answering for 2 s.
    l.device.set_silent(true);
    l.run_for(Duration::from_secs(2));
    l.device.set_silent(false);
    l.run_for(Duration::from_secs(4));
    let stalled = l
        .events
        .iter()
        .position(|(_, e)| *e == LidarEvent::Stalled)
        .expect("stall reported");
    assert!(
        l.events[stalled..]
            .iter()
            .any(|(_, e)| matches!(e, LidarEvent::Restarting { .. }))
    );
    let restarted_scans: Vec<Scan> = l
        .scans
        .iter()
        .filter(|s| s.stamp > Timestamp::from_secs_f64(4.0))
        .cloned()
        .collect();
    check_scans(&restarted_scans, 355..=372);
    assert_eq!(l.session.status().state, LidarState::Scanning);
    assert!(l.session.status().restarts_total >= 1);
}

#[test]
fn lockstep_cut_cable_resyncs_without_restart_if_short() {
    let mut l = Lockstep::new(LidarOptions::default(), DeviceOptions::default());
    l.run_for(Duration::from_secs(2));
    // 300 ms of lost bytes mid-stream: shorter than the stall timeout, so the decoder just
    // resynchronises.
    l.cut_until = Some(l.now + Duration::from_millis(300));
    l.run_for(Duration::from_secs(2));
    assert!(
        !l.events.iter().any(|(_, e)| *e == LidarEvent::Stalled),
        "{:?}",
        l.events
    );
    let late: Vec<Scan> = l
        .scans
        .iter()
        .filter(|s| s.stamp > Timestamp::from_secs_f64(2.5))
        .cloned()
        .collect();
    check_scans(&late, 355..=372);
}

#[test]
fn lockstep_chunked_reads_still_give_smooth_sample_times() {
    let mut l = Lockstep::new(LidarOptions::default(), DeviceOptions::default());
    // Reads every 16 ms (the FTDI/CP210x latency timer), each carrying about 32 nodes.
    l.step = Duration::from_millis(16);
    l.run_for(Duration::from_secs(4));
    check_scans(&l.scans[1..], 355..=372);
    for s in &l.scans[1..] {
        for w in s.samples.windows(2) {
            let dt = w[1].offset_us - w[0].offset_us;
            // 500 µs per sample on the wire; reading in 16 ms chunks must not show through.
            assert!((300..=800).contains(&dt), "step {dt} µs");
        }
    }
}
