//! The daemon's configuration: one TOML file (`/etc/relaxd/relaxd.toml` on the drone), each
//! module's options in its own section, every field with a default.
//!
//! Errors name the file, the line and the key; [`Config::validate`] collects every bad value in
//! one error instead of stopping at the first.

use crate::autopilot::LinkOptions;
use crate::lidar::LidarOptions;
use crate::localization::LocalizationConfig;
use crate::mapping::live::MappingConfig;
use crate::mission::MissionOptions;
use crate::navigator::NavigatorOptions;
use crate::policy::ReactiveBaselineOptions;
use crate::route::PlanningConfig;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Errors reading or checking a configuration file.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config file {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The TOML did not parse or a key has the wrong type or is unknown.
    #[error("{path}:{line}:{column}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line of the offending key or value (0 when unknown).
        line: usize,
        /// 1-based column.
        column: usize,
        /// What the parser said (names the key).
        message: String,
    },
    /// Values parsed but are out of range.
    #[error("{path}: invalid configuration:\n  {}", problems.join("\n  "))]
    Invalid {
        /// The file (or `<defaults>` / `<command line>`).
        path: PathBuf,
        /// One line per bad value, each naming its key.
        problems: Vec<String>,
    },
}

/// How to reach the autopilot, plus the MAVLink session options.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AutopilotConfig {
    /// Connection string: `serial:PATH:BAUD` (default `serial:/dev/serial0:921600`: PX4's
    /// TELEM2 on the Pi's UART, as `firmware-config/` sets it up), `udpin:HOST:PORT` (PX4
    /// SITL's onboard link sends to 14540; `relax sim` passes its own with `--mavlink`) or
    /// `udpout:HOST:PORT`.
    pub connection: String,
    /// How long to wait for the first heartbeat at start-up before giving up, seconds.
    pub heartbeat_wait_s: f64,
    /// MAVLink session settings.
    pub link: LinkOptions,
    /// `[autopilot.params]`: PX4's failsafe parameters, read before relax takes control.
    pub params: crate::autopilot::params::ParamCheckOptions,
    /// `[autopilot.signing]`: MAVLink 2 signing on the link (off by default).
    pub signing: crate::autopilot::signing::SigningOptions,
}

impl Default for AutopilotConfig {
    fn default() -> Self {
        AutopilotConfig {
            connection: "serial:/dev/serial0:921600".into(),
            heartbeat_wait_s: 30.0,
            link: LinkOptions::default(),
            params: crate::autopilot::params::ParamCheckOptions::default(),
            signing: crate::autopilot::signing::SigningOptions::default(),
        }
    }
}

impl AutopilotConfig {
    /// Problems with the values, each naming its key under `autopilot`.
    pub fn problems(&self) -> Vec<String> {
        let mut p = Vec::new();
        if let Err(e) = self
            .connection
            .parse::<crate::autopilot::transport::ConnectionString>()
        {
            p.push(format!("autopilot.connection: {e}"));
        }
        // A Duration is built from it: NaN, infinite or negative would panic.
        if !(self.heartbeat_wait_s > 0.0 && self.heartbeat_wait_s <= 3600.0) {
            p.push(format!(
                "autopilot.heartbeat_wait_s must be > 0 and <= 3600 s, got {}",
                self.heartbeat_wait_s
            ));
        }
        p.extend(self.link.problems());
        p.extend(self.params.problems());
        p.extend(self.signing.problems());
        p
    }
}

/// Which policy picks the navigator's moves.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyConfig {
    /// `baseline` (default): the classical reactive rule (steer to the free sector closest to
    /// the target); `onnx`: a trained Q-network (`model`), behind the navigator's shield.
    /// *(ours)* The D3QN flies the farm as well as the baseline (both 100% over farm seeds
    /// 0-199) but,
    /// flown in place of the baseline, it timed out in the GPS-denied
    /// arena circuit and, with the shield off, hit a pole on the survey circuit. A D3QN trained
    /// in the arena too flew 308 of 320 GPS-denied circuits against the baseline's 318; so the
    /// baseline stays the default.
    pub kind: String,
    /// `onnx`: the model file (relative paths are relative to the working directory, which
    /// systemd sets to `/var/lib/relaxd`), or `builtin:d3qn` (default): the committed
    /// `models/d3qn.onnx`, built into the binary.
    pub model: PathBuf,
    /// `onnx`: `"auto"` (default) flies a plain dense/ReLU model with relax's own kernel once
    /// it matched tract's answers at load, and any other graph with tract; `"tract"`: tract always.
    pub engine: crate::policy::OnnxEngine,
    /// `[policy.baseline]`: the baseline's clearances.
    pub baseline: ReactiveBaselineOptions,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        PolicyConfig {
            kind: "baseline".into(),
            model: PathBuf::from(crate::policy::onnx::BUILTIN_MODEL),
            engine: crate::policy::OnnxEngine::Auto,
            baseline: ReactiveBaselineOptions::default(),
        }
    }
}

impl PolicyConfig {
    /// Problems with the values, each naming its key under `policy`; `det_range_m` is the
    /// navigator's (the baseline's clearances must stay below it).
    pub fn problems(&self, det_range_m: f64) -> Vec<String> {
        let mut p = Vec::new();
        if !["baseline", "onnx"].contains(&self.kind.as_str()) {
            p.push(format!(
                "policy.kind = {:?} is not known (known: \"baseline\", \"onnx\")",
                self.kind
            ));
        }
        if self.model.as_os_str().is_empty() {
            p.push("policy.model must name a model file or \"builtin:d3qn\"".into());
        }
        p.extend(self.baseline.problems("policy.baseline", det_range_m));
        p
    }
}

/// The whole daemon configuration.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// `[lidar]`: port and protocol session.
    pub lidar: LidarOptions,
    /// `[autopilot]`.
    pub autopilot: AutopilotConfig,
    /// `[navigator]`.
    pub navigator: NavigatorOptions,
    /// `[policy]`.
    pub policy: PolicyConfig,
    /// `[mission]`.
    pub mission: MissionOptions,
    /// `[planning]`: the survey map and the mission planner.
    pub planning: PlanningConfig,
    /// `[mapping]`: mapping mode (the survey map built live in flight).
    pub mapping: MappingConfig,
    /// `[localization]`: localization mode in the survey map (`planning.map`).
    pub localization: LocalizationConfig,
    /// `[recorder]`: the flight recorder (one MCAP file per flight).
    pub recorder: crate::recorder::RecorderConfig,
    /// `[heading_aid]`: PX4's heading checked against the survey map in GPS missions.
    pub heading_aid: crate::heading::HeadingAidConfig,
}

/// Parses a command-line point `"X,Y"` (metres), naming what is wrong.
pub fn parse_xy(s: &str) -> Result<[f64; 2], String> {
    let parts: Vec<&str> = s.split(',').collect();
    if parts.len() != 2 {
        return Err(format!("expected X,Y (two numbers), got {s:?}"));
    }
    let num = |name: &str, v: &str| {
        v.trim()
            .parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .ok_or_else(|| format!("{name} in {s:?} is not a finite number"))
    };
    Ok([num("X", parts[0])?, num("Y", parts[1])?])
}

/// Lays `over` onto `base`: tables merge key by key, any other value replaces.
fn merge_tables(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge_tables(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// 1-based line and column of a byte offset.
fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let column = before.len() - before.rfind('\n').map_or(0, |i| i + 1) + 1;
    (line, column)
}

impl Config {
    /// Parses configuration text; `path` only names the source in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Config, ConfigError> {
        let cfg = Config::parse_unvalidated(text, path)?;
        cfg.validate(path)?;
        Ok(cfg)
    }

    /// [`Config::parse`] without the range checks: for a caller that reports the problems of
    /// [`Config::validate`] itself and still uses the sections that are valid (`relaxd check`).
    pub fn parse_unvalidated(text: &str, path: &Path) -> Result<Config, ConfigError> {
        let parse_error = |e: toml::de::Error| {
            let (line, column) = e.span().map_or((0, 0), |s| line_col(text, s.start));
            ConfigError::Parse {
                path: path.to_path_buf(),
                line,
                column,
                message: e.message().to_string(),
            }
        };
        // Read once as written, for errors that point at the file's line: unknown keys, types.
        let _: Config = toml::from_str(text).map_err(parse_error)?;
        // Then read the file laid over the daemon's defaults. Deserialising the text alone
        // would fill a half-written nested section (`[mapping.slam.loop_closure]` with one key)
        // from that struct's own `Default`, which is not always the daemon's: the live mapper
        // and the localizer set some nested values of their own.
        let over: toml::Table = toml::from_str(text).map_err(parse_error)?;
        let mut merged = toml::Table::try_from(Config::default())
            .expect("the default configuration serialises to TOML");
        merge_tables(&mut merged, over);
        toml::Value::Table(merged).try_into().map_err(parse_error)
    }

    /// Reads and checks a configuration file.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let cfg = Config::load_unvalidated(path)?;
        cfg.validate(path)?;
        Ok(cfg)
    }

    /// Reads a configuration file without the range checks ([`Config::parse_unvalidated`]).
    pub fn load_unvalidated(path: &Path) -> Result<Config, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Config::parse_unvalidated(&text, path)
    }

    /// Checks value ranges, collecting every problem: each section's own `problems()` and the
    /// bounds between sections.
    pub fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        let problems = self.problems();
        if problems.is_empty() {
            Ok(())
        } else {
            Err(ConfigError::Invalid {
                path: path.to_path_buf(),
                problems,
            })
        }
    }

    /// Every value out of range, one line each naming its key (empty when all are valid).
    pub fn problems(&self) -> Vec<String> {
        let mut problems = self.lidar.problems();
        problems.extend(self.autopilot.problems());
        problems.extend(self.navigator.problems());
        problems.extend(self.policy.problems(self.navigator.det_range_m));
        problems.extend(self.mission.problems());
        problems.extend(self.planning.problems());
        problems.extend(self.mapping.problems());
        problems.extend(self.localization.problems());
        problems.extend(self.heading_aid.problems());
        if self.mission.target_frame == crate::mission::TargetFrame::Map
            && self.planning.map.is_none()
        {
            problems.push(
                "mission.target_frame = \"map\" needs planning.map (or --map): the survey map whose frame the target is in".into(),
            );
        }
        if self.localization.enabled && self.planning.placement == crate::route::MapPlacement::Geo {
            problems.push(
                "planning.placement = \"geo\" cannot be used with localization.enabled: scan matching places the map (planning.map_origin_in_local_m is its first guess); use \"auto\" or \"offset\"".into(),
            );
        }
        problems.extend(self.recorder.problems());
        problems
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_default_file_equals_the_code_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("systemd/relaxd.toml");
        let cfg = Config::load(&path).expect("shipped config parses");
        assert_eq!(cfg, Config::default());
    }

    #[test]
    fn shipped_default_file_names_every_key() {
        // Keys the code has but the file leaves out, as dotted paths.
        fn missing(code: &toml::Table, file: &toml::Table, at: &str, out: &mut Vec<String>) {
            for (k, v) in code {
                let path = format!("{at}{k}");
                match (v, file.get(k)) {
                    (toml::Value::Table(c), Some(toml::Value::Table(f))) => {
                        missing(c, f, &format!("{path}."), out)
                    }
                    (_, None) => out.push(path),
                    _ => {}
                }
            }
        }
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("systemd/relaxd.toml");
        let file: toml::Table = toml::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let code = toml::Table::try_from(Config::default()).unwrap();
        let mut out = Vec::new();
        missing(&code, &file, "", &mut out);
        assert!(out.is_empty(), "systemd/relaxd.toml leaves out {out:?}");
    }

    #[test]
    fn unknown_key_names_file_line_and_key() {
        let text = "[mission]\naltitude_m = 3.0\nalitude = 4\n";
        let err = Config::parse(text, Path::new("x.toml")).unwrap_err();
        let msg = err.to_string();
        assert!(msg.starts_with("x.toml:3:"), "{msg}");
        assert!(msg.contains("alitude"), "{msg}");
    }

    #[test]
    fn wrong_type_names_line() {
        let text = "[mission]\n\naltitude_m = \"high\"\n";
        let msg = Config::parse(text, Path::new("y.toml"))
            .unwrap_err()
            .to_string();
        assert!(msg.starts_with("y.toml:3:"), "{msg}");
    }

    #[test]
    fn a_partial_nested_section_keeps_the_daemons_defaults_for_the_rest() {
        // The live mapper's defaults differ from the offline mapper's (SlamOptions::default);
        // setting one key of a nested section must not bring back the offline ones.
        let text = "[mapping.slam.loop_closure]\nmin_keyframe_gap = 15\n\n[mapping.slam.update]\nfree_stop_m = 0.1\n";
        let cfg = Config::parse(text, Path::new("p.toml")).expect("valid");
        let d = Config::default();
        let (lc, dlc) = (&cfg.mapping.slam.loop_closure, &d.mapping.slam.loop_closure);
        assert_eq!(lc.min_keyframe_gap, 15);
        assert_eq!(lc.optimise_every_keyframes, dlc.optimise_every_keyframes);
        assert_eq!(cfg.mapping.slam.update.free_stop_m, 0.1);
        assert_eq!(
            cfg.mapping.slam.update.free_stop_per_m,
            d.mapping.slam.update.free_stop_per_m
        );
        assert_eq!(cfg.mapping.slam.resolution_m, d.mapping.slam.resolution_m);
    }

    /// Every bound `Config::validate` checks: `[section]` and a value just outside the bound (or
    /// NaN, or infinite); the message must name `section.key`.
    const OUT_OF_RANGE: &[(&str, &str)] = &[
        ("lidar", "port = \"\""),
        ("lidar", "baud = 0"),
        ("lidar", "settle_ms = 9"),
        ("lidar", "settle_ms = 2001"),
        ("lidar", "reset_ms = 99"),
        ("lidar", "reset_ms = 5001"),
        ("lidar", "reply_timeout_ms = 49"),
        ("lidar", "reply_timeout_ms = 10001"),
        ("lidar", "reply_retries = 11"),
        ("lidar", "first_data_timeout_ms = 99"),
        ("lidar", "first_data_timeout_ms = 20001"),
        ("lidar", "stall_timeout_ms = 99"),
        ("lidar", "stall_timeout_ms = 10001"),
        ("lidar", "max_health_resets = 11"),
        ("lidar.mount", "yaw_deg = 360.5"),
        ("lidar.mount", "yaw_deg = nan"),
        ("lidar.mount", "x_m = 1.01"),
        ("lidar.mount", "x_m = inf"),
        ("lidar.mount", "y_m = -1.01"),
        ("autopilot", "connection = \"tcp:1.2.3.4:5760\""),
        ("autopilot", "connection = \"udpin:0.0.0.0:99999\""),
        ("autopilot", "heartbeat_wait_s = 0.0"),
        ("autopilot", "heartbeat_wait_s = nan"),
        ("autopilot", "heartbeat_wait_s = inf"),
        ("autopilot", "heartbeat_wait_s = 3601.0"),
        ("autopilot.link", "system_id = 0"),
        ("autopilot.link", "component_id = 0"),
        ("autopilot.link", "heartbeat_hz = 0.19"),
        ("autopilot.link", "heartbeat_hz = 10.5"),
        ("autopilot.link", "heartbeat_hz = nan"),
        ("autopilot.link", "heartbeat_timeout_s = 0.9"),
        ("autopilot.link", "heartbeat_timeout_s = inf"),
        ("autopilot.link", "command_timeout_s = 0.04"),
        ("autopilot.link", "command_timeout_s = 5.1"),
        ("autopilot.link", "command_timeout_s = nan"),
        ("autopilot.link", "command_retries = 11"),
        ("autopilot.link", "setpoint_hz = 2.0"),
        ("autopilot.link", "setpoint_hz = 101.0"),
        ("autopilot.link", "setpoint_hz = inf"),
        ("autopilot.link", "setpoint_liveness_s = 0.09"),
        ("autopilot.link", "setpoint_liveness_s = 0.91"),
        ("autopilot.link", "setpoint_liveness_s = inf"),
        ("autopilot.link", "setpoint_liveness_s = nan"),
        (
            "autopilot.link",
            "message_intervals = [{ msg_id = 30, hz = inf }]",
        ),
        (
            "autopilot.link",
            "message_intervals = [{ msg_id = 1, hz = 1.0 }, { msg_id = 30, hz = 1001.0 }]",
        ),
        ("navigator", "step_m = 0.0"),
        ("navigator", "det_range_m = 12.5"),
        ("navigator", "min_range_m = nan"),
        ("navigator", "reach_radius_m = inf"),
        ("navigator", "arrive_margin_m = -0.1"),
        ("navigator", "approach_m = -1.0"),
        ("navigator", "trust_raw_below_m = -1.0"),
        ("navigator", "speckle_below_m = nan"),
        ("navigator", "speckle_tolerance_m = 0.0"),
        ("navigator", "shield_m = 5.0"),
        ("navigator", "shield_corridor_m = 2.5"),
        ("navigator", "squeeze_corridor_m = 0.8"),
        ("navigator", "squeeze_shield_m = 1.1"),
        ("navigator", "shield_lead_s = 3.5"),
        ("navigator", "ground_min_depression_deg = 90.0"),
        ("navigator", "ground_tolerance_m = inf"),
        ("policy", "kind = \"magic\""),
        ("policy", "model = \"\""),
        ("policy.baseline", "clearance_m = 0.0"),
        ("policy.baseline", "clearance_m = 5.0"),
        ("policy.baseline", "clearance_m = nan"),
        ("policy.baseline", "neighbour_clearance_m = -0.5"),
        ("policy.baseline", "neighbour_clearance_m = inf"),
        ("mission", "lookahead_m = inf"),
        ("mission", "altitude_tolerance_m = inf"),
        ("mission", "setpoint_warmup_s = inf"),
        ("mission", "time_limit_s = inf"),
        ("mission", "lidar_timeout_s = inf"),
        ("mission", "lidar_land_after_s = inf"),
        ("mission", "telemetry_timeout_s = inf"),
        ("mission", "mode_change_grace_s = -0.1"),
        ("mission", "mode_change_grace_s = 10.5"),
        ("mission", "mode_change_grace_s = nan"),
        ("planning", "map = \"\""),
        ("planning", "map_origin_in_local_m = [inf, 0.0]"),
        ("planning.inflate", "vehicle_radius_m = inf"),
        ("planning.inflate", "margin_m = nan"),
        ("mapping", "checkpoint_s = inf"),
        ("mapping", "min_height_m = -0.5"),
        ("mapping", "min_height_m = nan"),
        ("mapping", "maps_dir = \"\""),
        ("localization", "rate_hz = nan"),
        ("localization.localizer", "levels = 7"),
        ("localization.localizer", "occupied_probability = 1.0"),
        ("localization.localizer", "free_probability = 0.5"),
        ("localization.localizer", "min_points = 2"),
        ("localization.localizer", "max_jump_m = inf"),
        ("localization.localizer", "max_jump_rad = 0.0"),
        ("localization.localizer", "min_score = 1.5"),
        ("localization.localizer", "inlier_distance_m = nan"),
        ("localization.localizer", "min_inlier_fraction = -0.1"),
        (
            "localization.localizer",
            "full_quality_inlier_fraction = 0.4",
        ),
        ("localization.localizer", "max_position_variance_m2 = 0.0"),
        ("localization.localizer", "max_yaw_variance_rad2 = inf"),
        ("localization.localizer", "diverge_after = 0"),
        ("localization.localizer", "init_search_radius_m = -1.0"),
        ("localization.localizer", "init_search_range_rad = inf"),
        ("localization.localizer", "search_step_m = 0.0"),
        ("localization.localizer", "search_step_rad = 3.2"),
        ("localization.localizer", "search_max_candidates = 0"),
        ("localization.localizer", "search_points = 2"),
        ("localization.localizer", "search_sigma_m = nan"),
        ("localization.localizer", "search_refine = 0"),
        ("mission", "mode_confirm_s = 0.1"),
        ("mission", "settle_speed_m_s = nan"),
        ("mission", "settle_hold_s = -1.0"),
        ("mission", "settle_timeout_s = inf"),
        ("mission", "command_attempts = 0"),
        ("autopilot.params", "mavlink_instance = 10"),
        ("autopilot.params", "max_offboard_loss_s = inf"),
        ("autopilot.params", "read_timeout_s = 0.5"),
        ("autopilot.signing", "key_file = \"\""),
        ("localization.localizer.matcher", "iterations_fine = 0"),
        ("recorder", "directory = \"\""),
        ("recorder", "max_file_mb = 0.5"),
        ("recorder", "max_file_mb = nan"),
        ("recorder", "budget_mb = 10.0"),
        ("recorder", "budget_mb = inf"),
        ("recorder", "flush_s = 0.05"),
        ("recorder", "flush_s = 61.0"),
        (
            "localization.localizer.matcher",
            "max_translation_step_m = inf",
        ),
    ];

    /// Values at the edge of each bound just checked, which must pass.
    const AT_THE_BOUND: &[(&str, &str)] = &[
        (
            "lidar",
            "settle_ms = 10\nreset_ms = 5000\nreply_timeout_ms = 50\nreply_retries = 10",
        ),
        (
            "lidar",
            "first_data_timeout_ms = 20000\nstall_timeout_ms = 100\nmax_health_resets = 0",
        ),
        (
            "lidar.mount",
            "yaw_deg = -360.0\nupside_down = true\nx_m = 1.0\ny_m = -1.0",
        ),
        (
            "autopilot",
            "heartbeat_wait_s = 3600.0\nconnection = \"serial:/dev/serial0:921600\"",
        ),
        (
            "autopilot.link",
            "system_id = 255\nheartbeat_hz = 0.2\nheartbeat_timeout_s = 30.0",
        ),
        (
            "autopilot.link",
            "command_timeout_s = 0.05\ncommand_retries = 10\nsetpoint_hz = 100.0",
        ),
        ("autopilot.link", "setpoint_liveness_s = 0.9"),
        ("autopilot.link", "setpoint_liveness_s = 0.1"),
        (
            "autopilot.link",
            "message_intervals = [{ msg_id = 30, hz = 0.0 }, { msg_id = 32, hz = -1.0 }]",
        ),
        (
            "policy.baseline",
            "clearance_m = 4.9\nneighbour_clearance_m = 0.0",
        ),
        ("mission", "mode_change_grace_s = 0.0"),
        ("mission", "mode_change_grace_s = 10.0"),
        (
            "autopilot.signing",
            "enabled = true\nlink_id = 255\nallow_unsigned_from_autopilot = false",
        ),
        ("mapping", "min_height_m = 0.0"),
        (
            "recorder",
            "max_file_mb = 1.0\nbudget_mb = 1.0\nflush_s = 0.1\nenabled = false",
        ),
        (
            "recorder",
            "max_file_mb = 4096.0\nbudget_mb = 4096.0\nflush_s = 60.0",
        ),
        (
            "localization.localizer",
            "min_score = 0.0\nmin_inlier_fraction = 0.0\nsearch_step_rad = 3.14159",
        ),
    ];

    #[test]
    fn every_bound_is_checked_and_names_its_key() {
        for (section, line) in OUT_OF_RANGE {
            let text = format!("[{section}]\n{line}\n");
            let key = format!("{section}.{}", line.split(' ').next().unwrap());
            match Config::parse(&text, Path::new("b.toml")) {
                Err(ConfigError::Invalid { problems, .. }) => assert!(
                    problems.iter().any(|p| p.starts_with(&key)),
                    "[{section}] {line}: {problems:?} does not name {key}"
                ),
                other => panic!("[{section}] {line}: {other:?}"),
            }
        }
        for (section, lines) in AT_THE_BOUND {
            let text = format!("[{section}]\n{lines}\n");
            if let Err(e) = Config::parse(&text, Path::new("g.toml")) {
                panic!("[{section}] {lines}: {e}");
            }
        }
        assert_eq!(Config::default().problems(), Vec::<String>::new());
    }

    #[test]
    fn bad_values_of_every_section_are_reported_together() {
        // GIVEN one bad value in each section, two in the navigator's
        let text = "[lidar]\nstall_timeout_ms = 5\n[autopilot.link]\nsetpoint_liveness_s = inf\n\
            [navigator]\nstep_m = 0.0\nshield_lead_s = 9.0\n[policy.baseline]\nclearance_m = 9.0\n\
            [mission]\ntime_limit_s = inf\n[planning.inflate]\nmargin_m = inf\n\
            [mapping]\ncheckpoint_s = inf\n[localization.localizer]\nlevels = 0\n";
        let Err(ConfigError::Invalid { problems, .. }) = Config::parse(text, Path::new("a.toml"))
        else {
            panic!("accepted");
        };
        // THEN each is named, once, in one error
        let want = [
            "lidar.stall_timeout_ms",
            "autopilot.link.setpoint_liveness_s",
            "navigator.step_m",
            "navigator.shield_lead_s",
            "policy.baseline.clearance_m",
            "mission.time_limit_s",
            "planning.inflate.margin_m",
            "mapping.checkpoint_s",
            "localization.localizer.levels",
        ];
        assert_eq!(problems.len(), want.len(), "{problems:#?}");
        for (p, w) in problems.iter().zip(want) {
            assert!(p.starts_with(w), "{p} should name {w}");
        }
    }

    #[test]
    fn unvalidated_parse_keeps_bad_values_for_validate_to_report() {
        let text = "[mission]\naltitude_m = 100.0\n[lidar]\nport = \"/dev/rplidar\"\n";
        let cfg = Config::parse_unvalidated(text, Path::new("u.toml")).expect("parses");
        assert_eq!(cfg.mission.altitude_m, 100.0);
        assert_eq!(cfg.lidar.port, "/dev/rplidar");
        assert!(cfg.lidar.problems().is_empty());
        match cfg.validate(Path::new("u.toml")) {
            Err(ConfigError::Invalid { problems, .. }) => {
                assert_eq!(problems.len(), 1, "{problems:?}");
                assert!(
                    problems[0].starts_with("mission.altitude_m"),
                    "{problems:?}"
                );
            }
            other => panic!("{other:?}"),
        }
        // Syntax and unknown keys still fail at once.
        assert!(
            Config::parse_unvalidated("[mission]\nalitude = 3\n", Path::new("u.toml")).is_err()
        );
    }

    #[test]
    fn out_of_range_values_are_all_reported() {
        let text = "[mission]\naltitude_m = 100.0\ntime_limit_s = -1\n";
        let msg = Config::parse(text, Path::new("z.toml"))
            .unwrap_err()
            .to_string();
        assert!(msg.contains("mission.altitude_m"), "{msg}");
        assert!(msg.contains("mission.time_limit_s"), "{msg}");
    }
}
