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
    /// Connection string: `udpin:HOST:PORT` (PX4 SITL's onboard link sends to 14540),
    /// `udpout:HOST:PORT`, or `serial:PATH:BAUD` (TELEM2 at 921600 on the Pi's UART).
    pub connection: String,
    /// How long to wait for the first heartbeat at start-up before giving up, seconds.
    pub heartbeat_wait_s: f64,
    /// MAVLink session settings.
    pub link: LinkOptions,
}

impl Default for AutopilotConfig {
    fn default() -> Self {
        AutopilotConfig {
            connection: "udpin:0.0.0.0:14540".into(),
            heartbeat_wait_s: 30.0,
            link: LinkOptions::default(),
        }
    }
}

/// Which policy picks the navigator's moves.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyConfig {
    /// `baseline` (default): the classical reactive rule (steer to the free sector closest to
    /// the target); `onnx`: a trained Q-network (`model`), behind the navigator's shield.
    /// *(ours)* The D3QN wins on the farm (99.8% over 1000 episodes, the baseline 99.1%) but,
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
        let cfg: Config = toml::Value::Table(merged).try_into().map_err(parse_error)?;
        cfg.validate(path)?;
        Ok(cfg)
    }

    /// Reads and checks a configuration file.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Config::parse(&text, path)
    }

    /// Checks value ranges, collecting every problem.
    pub fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        let mut problems = self.mission.problems();
        problems.extend(self.planning.problems());
        problems.extend(self.mapping.problems());
        problems.extend(self.localization.problems());
        problems.extend(self.lidar.problems());
        if self.autopilot.heartbeat_wait_s <= 0.0 {
            problems.push("autopilot.heartbeat_wait_s must be > 0".into());
        }
        if !["baseline", "onnx"].contains(&self.policy.kind.as_str()) {
            problems.push(format!(
                "policy.kind = {:?} is not known (known: \"baseline\", \"onnx\")",
                self.policy.kind
            ));
        }
        if self.policy.baseline.clearance_m.is_nan() || self.policy.baseline.clearance_m <= 0.0 {
            problems.push("policy.baseline.clearance_m must be > 0".into());
        }
        if let Err(e) = self.navigator.validate() {
            problems.push(format!("navigator.{e}"));
        }
        if problems.is_empty() {
            Ok(())
        } else {
            Err(ConfigError::Invalid {
                path: path.to_path_buf(),
                problems,
            })
        }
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
