//! The scripted pilot ([`super::pilot::Pilot`]) on a real ground-station link: MAVLink 2 over
//! UDP, in real time, as QGroundControl with a joystick would fly. This is an edge: it reads the
//! wall clock and moves datagrams; the flying is the sans-IO pilot's, the same one the lockstep
//! survey uses.

use super::pilot::{Pilot, PilotPhase, PilotPlan};
use crate::autopilot::wire::{Deframer, encode};
use crate::time::Timestamp;
use std::io::ErrorKind;
use std::net::{SocketAddr, UdpSocket};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// How a UDP pilot's flight ended.
#[derive(Clone, Debug)]
pub struct PilotOutcome {
    /// The phase the pilot was in at the end ([`PilotPhase::Done`]: circuit flown, disarmed).
    pub phase: PilotPhase,
    /// What the pilot noted, seconds since it started.
    pub notes: Vec<(f64, String)>,
}

/// Flies `plan` over UDP: listens on `bind` (where the autopilot's ground-station link sends)
/// and sends to `autopilot` (the link's own port), until the pilot has finished, `stop` is set,
/// or `limit` has passed. Errors only for a socket that cannot be bound or used.
pub fn fly_over_udp(
    plan: PilotPlan,
    bind: SocketAddr,
    autopilot: SocketAddr,
    stop: Arc<AtomicBool>,
    limit: Duration,
) -> std::io::Result<PilotOutcome> {
    let sock = UdpSocket::bind(bind).map_err(|e| {
        std::io::Error::new(
            e.kind(),
            format!("pilot: cannot bind UDP {bind} (the ground-station port): {e}"),
        )
    })?;
    let mut pilot = Pilot::new(plan);
    let mut deframer = Deframer::new();
    let (mut seq, mut buf, mut out) = (0u8, vec![0u8; 2048], Vec::new());
    let mut notes = Vec::new();
    let t0 = Instant::now();
    let now = || Timestamp::from_micros(t0.elapsed().as_micros() as u64);
    while !pilot.finished() && !stop.load(Ordering::Relaxed) && t0.elapsed() < limit {
        // Sleep in the socket until the pilot's next stick update, at most 50 ms.
        let wait = pilot
            .poll_timeout()
            .map_or(Duration::from_millis(50), |t| {
                Duration::from_micros(t.as_micros().saturating_sub(now().as_micros()))
            })
            .clamp(Duration::from_millis(1), Duration::from_millis(50));
        sock.set_read_timeout(Some(wait))?;
        match sock.recv_from(&mut buf) {
            Ok((n, _)) => {
                deframer.push_datagram(&buf[..n]);
                let t = now();
                while let Some(frame) = deframer.next() {
                    if let Ok((h, m)) = frame {
                        pilot.handle_message(t, h, &m);
                    }
                }
            }
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {}
            Err(e) => return Err(e),
        }
        let t = now();
        if pilot.poll_timeout().is_some_and(|d| d <= t) {
            pilot.handle_timeout(t);
        }
        while let Some(m) = pilot.poll_transmit() {
            let mut h = pilot.header();
            h.sequence = seq;
            seq = seq.wrapping_add(1);
            out.clear();
            encode(h, &m, &mut out);
            // A datagram per message, as MAVLink routers send them; a refused send (nobody
            // listening yet) is retried by the pilot's own schedule.
            let _ = sock.send_to(&out, autopilot);
        }
        notes.extend(
            pilot
                .drain_notes()
                .into_iter()
                .map(|(t, n)| (t.as_secs_f64(), n)),
        );
    }
    Ok(PilotOutcome {
        phase: pilot.phase().clone(),
        notes,
    })
}
