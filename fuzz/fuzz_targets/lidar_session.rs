//! The host lidar session driven by a script of reads, timeouts, stops and starts: no script
//! panics or makes the session stop asking for time.
#![no_main]

use libfuzzer_sys::fuzz_target;
use relax::lidar::{LidarOptions, LidarSession, ScanMode};
use relax::time::Timestamp;
use relax_fuzz::{Bytes, lidar_session as op};
use std::time::Duration;

fuzz_target!(|data: &[u8]| {
    let mut b = Bytes::new(data);
    let o = b.u8();
    let opts = LidarOptions {
        mode: if o & op::EXPRESS != 0 {
            ScanMode::Express
        } else {
            ScanMode::Standard
        },
        reply_retries: ((o >> 1) & 3) as u32,
        max_restarts: ((o >> 3) & 3) as u32,
        max_health_resets: ((o >> 5) & 3) as u32,
        ..LidarOptions::default()
    };
    let mut s = LidarSession::new(opts);
    let mut now = Timestamp(0);
    s.start(now);
    let mut last_scan_end = None;
    while !b.is_empty() {
        match b.u8() % op::OPS {
            op::BYTES => {
                let c = b.chunk();
                s.handle_bytes(now, c);
            }
            op::DEADLINE => {
                if let Some(t) = s.poll_timeout() {
                    now = now.max(t);
                }
                s.handle_timeout(now);
            }
            op::WAIT => {
                now += Duration::from_millis(b.u8() as u64);
                s.handle_timeout(now);
            }
            op::STOP => s.stop(now),
            _ => s.start(now),
        }
        while s.poll_transmit().is_some() {}
        let _ = s.poll_motor();
        while let Some(scan) = s.poll_scan() {
            // Revolutions come out in time order, never from the future.
            let end = scan.end_stamp();
            assert!(end <= now, "scan ends at {end} after now {now}");
            if let Some(prev) = last_scan_end {
                assert!(
                    end >= prev,
                    "scan ends at {end} before the previous one {prev}"
                );
            }
            last_scan_end = Some(end);
        }
        while s.poll_event().is_some() {}
        let _ = s.status();
    }
});
