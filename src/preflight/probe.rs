//! The tokio edge of the check: opens the lidar's serial port (with relaxd's own driver) and
//! the MAVLink transport, drives [`LidarCollector`] and [`AutopilotCollector`] side by side
//! under their deadlines, and loads the survey map and the ONNX model with relaxd's loaders.
//! Every decision is the collectors' and [`super::judge`]'s.

use super::autopilot::AutopilotCollector;
use super::lidar::LidarCollector;
use super::{AutopilotFacts, ConfigFacts, Facts, Gathered, LidarFacts, MapFacts, ModelFacts};
use crate::autopilot::transport::{ConnectionString, Transport};
use crate::autopilot::wire::Deframer;
use crate::config::Config;
use crate::lidar::LidarSession;
use crate::lidar::driver::{Clock, LidarOutput, open_serial};
use std::time::{Duration, Instant};
use tracing::debug;

/// Why [`ProbeOptions::new`] refused its values.
#[derive(Debug, thiserror::Error)]
pub enum ProbeOptionsError {
    /// A duration out of its range.
    #[error("{what} must be a number of seconds within {lo}..={hi}, got {got}")]
    OutOfRange {
        /// Which option.
        what: &'static str,
        /// Lowest accepted.
        lo: f64,
        /// Highest accepted.
        hi: f64,
        /// What was given.
        got: f64,
    },
}

/// How long the check waits.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct ProbeOptions {
    /// Each wait: for the lidar to answer and scan, for PX4's heartbeat, for PX4's answers.
    pub wait: Duration,
    /// How long the lidar's scan rate and returns are measured.
    pub lidar_window: Duration,
}

impl ProbeOptions {
    /// Checked options: `wait_s` within 0.5..=120, `lidar_window_s` within 0.5..=60.
    pub fn new(wait_s: f64, lidar_window_s: f64) -> Result<Self, ProbeOptionsError> {
        let check = |what, v: f64, lo, hi| {
            if (lo..=hi).contains(&v) {
                Ok(Duration::from_secs_f64(v))
            } else {
                Err(ProbeOptionsError::OutOfRange {
                    what,
                    lo,
                    hi,
                    got: v,
                })
            }
        };
        Ok(ProbeOptions {
            wait: check("the wait", wait_s, 0.5, 120.0)?,
            lidar_window: check("the lidar measuring window", lidar_window_s, 0.5, 60.0)?,
        })
    }
}

impl Default for ProbeOptions {
    fn default() -> Self {
        ProbeOptions {
            wait: Duration::from_secs(5),
            lidar_window: Duration::from_secs(2),
        }
    }
}

/// Gathers every fact of the check for `cfg` (the lidar and PX4 at the same time). A part
/// whose configuration section is invalid is not checked. Must run inside a tokio runtime.
pub async fn gather(cfg: &Config, config: ConfigFacts, opts: &ProbeOptions) -> Facts {
    let invalid = |section: &str, problems: Vec<String>| {
        (!problems.is_empty()).then(|| format!("[{section}] is invalid (see the config lines)"))
    };
    let map = match invalid("planning", cfg.planning.problems()).or_else(|| {
        cfg.localization
            .enabled
            .then(|| invalid("localization", cfg.localization.problems()))
            .flatten()
    }) {
        Some(why) => Gathered::NotChecked(why),
        None => Gathered::Facts(load_map(cfg)),
    };
    let model = match invalid("policy", cfg.policy.problems(cfg.navigator.det_range_m)) {
        Some(why) => Gathered::NotChecked(why),
        None => Gathered::Facts(load_model(cfg)),
    };
    let clock = Clock::new(Instant::now());
    let lidar = async {
        match invalid("lidar", cfg.lidar.problems()) {
            Some(why) => Gathered::NotChecked(why),
            None => Gathered::Facts(probe_lidar(cfg, clock, opts).await),
        }
    };
    let autopilot = async {
        match invalid("autopilot", cfg.autopilot.problems()) {
            Some(why) => Gathered::NotChecked(why),
            None => Gathered::Facts(probe_autopilot(cfg, clock, opts).await),
        }
    };
    let (lidar, autopilot) = tokio::join!(lidar, autopilot);
    Facts {
        config,
        lidar,
        autopilot,
        map,
        model,
    }
}

/// Loads `planning.map` as relaxd does (the planner built on it, and the localizer in
/// localization mode).
pub fn load_map(cfg: &Config) -> MapFacts {
    let Some(path) = &cfg.planning.map else {
        return MapFacts::NotConfigured {
            localization: cfg.localization.enabled,
        };
    };
    let image = match crate::mapping::map_file::load_map(path) {
        Ok(i) => i,
        Err(e) => return MapFacts::Failed(crate::route::RouteError::Map(e).to_string()),
    };
    if let Err(e) = crate::route::RoutePlanner::from_image(&image, &cfg.planning, path) {
        return MapFacts::Failed(format!("{}: {e}", path.display()));
    }
    let localizer = cfg.localization.enabled.then(|| {
        crate::localization::LiveLocalizer::new(
            &image,
            cfg.localization.clone(),
            cfg.planning.map_origin_in_local_m,
        )
        .map(|_| ())
        .map_err(|e| e.to_string())
    });
    MapFacts::Loaded {
        path: path.clone(),
        width: image.width,
        height: image.height,
        resolution_m: image.resolution,
        planner: cfg.planning.planner.clone(),
        localizer,
    }
}

/// Loads the ONNX model `policy.model` names, as relaxd does (shapes and layout checked).
pub fn load_model(cfg: &Config) -> ModelFacts {
    use crate::policy::onnx::{BUILTIN_D3QN, BUILTIN_MODEL, OnnxPolicy};
    if cfg.policy.kind != "onnx" {
        return ModelFacts::Baseline;
    }
    let loaded = if cfg.policy.model.as_os_str() == BUILTIN_MODEL {
        OnnxPolicy::from_bytes_with(BUILTIN_D3QN, BUILTIN_MODEL, cfg.policy.engine)
    } else {
        OnnxPolicy::load_with(&cfg.policy.model, cfg.policy.engine)
    };
    match loaded {
        Ok(p) => ModelFacts::Loaded {
            file: p.file().to_string(),
            engine: p.engine().to_string(),
        },
        Err(e) => ModelFacts::Failed(e.to_string()),
    }
}

/// Starts the lidar with relaxd's driver, collects until the collector is done, stops it.
async fn probe_lidar(cfg: &Config, clock: Clock, opts: &ProbeOptions) -> LidarFacts {
    let mut collector = LidarCollector::new(
        clock.now(),
        &cfg.lidar,
        cfg.mission.lidar_timeout_s,
        opts.wait,
        opts.lidar_window,
    );
    let (io, motor) = match open_serial(&cfg.lidar.port, cfg.lidar.baud) {
        Ok(x) => x,
        Err(e) => return collector.unopened(e.to_string()),
    };
    debug!(port = %cfg.lidar.port, "lidar port open");
    let (tx, mut rx) = tokio::sync::mpsc::channel::<LidarOutput>(16);
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let task = tokio::spawn(crate::lidar::driver::run(
        io,
        motor,
        LidarSession::new(cfg.lidar.clone()),
        clock,
        tx,
        async move {
            let _ = stop_rx.await;
        },
    ));
    while !collector.done(clock.now()) {
        let deadline = clock.instant(collector.deadline());
        tokio::select! {
            item = rx.recv() => match item {
                Some(out) => {
                    debug!("lidar: {out:?}");
                    collector.on_output(clock.now(), &out);
                }
                // The driver ended (port closed or failed).
                None => break,
            },
            _ = tokio::time::sleep_until(deadline) => {}
        }
    }
    // STOP and the motor off, as relaxd leaves the A1.
    let _ = stop_tx.send(());
    drop(rx);
    let driver_error = match tokio::time::timeout(Duration::from_secs(2), task).await {
        Ok(Ok(Ok(_))) => None,
        Ok(Ok(Err(e))) => Some(e.to_string()),
        Ok(Err(e)) => Some(format!("the lidar driver failed: {e}")),
        Err(_) => Some("the lidar driver did not stop within 2 s".into()),
    };
    collector.finish(driver_error)
}

/// Listens to PX4 on `autopilot.connection` until the collector is done.
async fn probe_autopilot(cfg: &Config, clock: Clock, opts: &ProbeOptions) -> AutopilotFacts {
    let mut collector = AutopilotCollector::new(
        clock.now(),
        &cfg.autopilot,
        cfg.localization.enabled,
        opts.wait,
    );
    let conn: ConnectionString = match cfg.autopilot.connection.parse() {
        Ok(c) => c,
        Err(e) => return collector.unopened(format!("{e}")),
    };
    let transport = match Transport::open(&conn).await {
        Ok(t) => t,
        Err(e) => return collector.unopened(e.to_string()),
    };
    debug!(connection = %cfg.autopilot.connection, "listening for PX4");
    let mut deframer = Deframer::default();
    let mut buf = vec![0u8; 4096];
    let mut out = Vec::with_capacity(2048);
    let mut io_error = None;
    collector.handle_timeout(clock.now());
    loop {
        out.clear();
        while collector.poll_transmit_frame(&mut out) {}
        if !out.is_empty()
            && let Err(e) = transport.send(&out).await
        {
            io_error = Some(format!("send: {e}"));
            break;
        }
        if collector.done(clock.now()) {
            break;
        }
        let wake = collector
            .poll_timeout()
            .map(|t| clock.instant(t))
            .unwrap_or_else(|| tokio::time::Instant::now() + Duration::from_millis(200));
        tokio::select! {
            r = transport.recv(&mut buf) => match r {
                Ok(n) => {
                    if transport.is_datagram() {
                        deframer.push_datagram(&buf[..n]);
                    } else {
                        deframer.push(&buf[..n]);
                    }
                    let now = clock.now();
                    while let Some(frame) = deframer.next() {
                        match frame {
                            Ok((h, m)) => collector.handle_message(now, h, &m),
                            Err(e) => debug!("mavlink frame dropped: {e}"),
                        }
                    }
                }
                Err(e) => {
                    io_error = Some(format!("receive: {e}"));
                    break;
                }
            },
            _ = tokio::time::sleep_until(wake) => collector.handle_timeout(clock.now()),
        }
    }
    collector.finish(clock.now(), io_error)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_are_bounded() {
        assert!(ProbeOptions::new(5.0, 2.0).is_ok());
        let e = ProbeOptions::new(0.1, 2.0).unwrap_err().to_string();
        assert!(e.contains("the wait") && e.contains("0.1"), "{e}");
        assert!(ProbeOptions::new(5.0, f64::NAN).is_err());
        assert!(ProbeOptions::new(f64::INFINITY, 2.0).is_err());
    }

    #[tokio::test]
    async fn a_missing_lidar_port_and_a_silent_link_are_named() {
        let mut cfg = Config::default();
        cfg.lidar.port = "/dev/does-not-exist-lidar".into();
        // A port nobody sends to.
        cfg.autopilot.connection = "udpin:127.0.0.1:0".into();
        let opts = ProbeOptions::new(0.5, 0.5).unwrap();
        let config = ConfigFacts {
            source: "test".into(),
            problems: Vec::new(),
            start: Default::default(),
            target: None,
            localization: false,
        };
        let facts = gather(&cfg, config, &opts).await;
        let Gathered::Facts(l) = &facts.lidar else {
            panic!("{:?}", facts.lidar)
        };
        assert!(
            l.open_error
                .as_deref()
                .is_some_and(|e| e.contains("/dev/does-not-exist-lidar")),
            "{l:?}"
        );
        let Gathered::Facts(a) = &facts.autopilot else {
            panic!("{:?}", facts.autopilot)
        };
        assert!(a.heard.is_none() && a.open_error.is_none(), "{a:?}");
        let report = super::super::judge(&facts);
        let text: Vec<String> = report.lines.iter().map(|l| l.to_string()).collect();
        assert!(!report.flight_could_start(), "{text:#?}");
        assert!(
            text.iter()
                .any(|l| l.starts_with("FAIL autopilot: no heartbeat on udpin:127.0.0.1:0")),
            "{text:#?}"
        );
        assert_eq!(
            facts.map,
            Gathered::Facts(MapFacts::NotConfigured {
                localization: false
            })
        );
        assert_eq!(facts.model, Gathered::Facts(ModelFacts::Baseline));
    }
}
