//! relaxd as `relax sim`'s child process: started, watched, stopped, and reaped with the kernel's
//! account of what it used (`wait4`'s rusage: peak resident set and CPU time), so that every
//! real-time flight also measures relaxd's resource budget.

use anyhow::{Context, Result};
use std::os::unix::process::ExitStatusExt;
use std::process::{Child, Command, ExitStatus};
use std::time::{Duration, Instant};

/// What relaxd used from its start to its exit, as the kernel counted it.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Usage {
    /// Peak resident set size, bytes (`ru_maxrss`; `VmHWM` in `/proc/PID/status`).
    pub peak_rss_bytes: u64,
    /// CPU time, user plus system, seconds.
    pub cpu_s: f64,
    /// Wall time from the start to the exit, seconds.
    pub wall_s: f64,
}

impl Usage {
    /// CPU time as a percentage of one core over the wall time.
    pub fn core_percent(&self) -> f64 {
        if self.wall_s > 0.0 {
            100.0 * self.cpu_s / self.wall_s
        } else {
            0.0
        }
    }

    /// One line for the terminal.
    pub fn summary(&self) -> String {
        format!(
            "relaxd used: peak RSS {:.1} MB, CPU {:.2} s in {:.1} s ({:.1}% of one core)",
            self.peak_rss_bytes as f64 / 1e6,
            self.cpu_s,
            self.wall_s,
            self.core_percent()
        )
    }

    /// The same for `--json`.
    pub fn json(&self) -> serde_json::Value {
        serde_json::json!({
            "peak_rss_mb": (self.peak_rss_bytes as f64 / 1e4).round() / 100.0,
            "cpu_s": (self.cpu_s * 1000.0).round() / 1000.0,
            "wall_s": (self.wall_s * 10.0).round() / 10.0,
            "core_percent": (self.core_percent() * 100.0).round() / 100.0,
        })
    }
}

/// A running relaxd.
pub struct Daemon {
    child: Child,
    started: Instant,
    exit: Option<(ExitStatus, Usage)>,
}

impl Daemon {
    /// Starts `cmd`.
    pub fn spawn(cmd: &mut Command) -> Result<Daemon> {
        let started = Instant::now();
        let child = cmd.spawn().context("cannot start relaxd")?;
        Ok(Daemon {
            child,
            started,
            exit: None,
        })
    }

    /// Its process id.
    pub fn id(&self) -> u32 {
        self.child.id()
    }

    /// Its exit status, if it has exited (reaping it then, without waiting).
    pub fn try_exit(&mut self) -> Option<ExitStatus> {
        if self.exit.is_none() {
            self.exit = self.reap(libc::WNOHANG);
        }
        self.exit.map(|(st, _)| st)
    }

    /// What it used, once it has exited and been reaped.
    pub fn usage(&self) -> Option<Usage> {
        self.exit.map(|(_, u)| u)
    }

    /// SIGTERM (relaxd lands if airborne and saves its map), then SIGKILL after `grace`; its exit
    /// status, `None` if it could not be reaped.
    pub fn stop(&mut self, grace: Duration) -> Option<ExitStatus> {
        if let Some(st) = self.try_exit() {
            return Some(st);
        }
        let pid = nix::unistd::Pid::from_raw(self.child.id() as i32);
        let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM);
        let until = Instant::now() + grace;
        while Instant::now() < until {
            if let Some(st) = self.try_exit() {
                return Some(st);
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGKILL);
        self.exit = self.reap(0);
        self.exit.map(|(st, _)| st)
    }

    /// `wait4` on the child (`flags` 0: blocking; `WNOHANG`: not). std's `Child` has no way to
    /// hand back the rusage, so the child is reaped here and std's handle is never waited on.
    fn reap(&mut self, flags: i32) -> Option<(ExitStatus, Usage)> {
        let mut status = 0;
        // SAFETY: an all-zero rusage is a valid value of the plain C struct, which wait4 fills.
        let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
        let pid = self.child.id() as libc::pid_t;
        // SAFETY: wait4 writes only into `status` and `ru`, both alive and of the right types.
        let r = unsafe { libc::wait4(pid, &mut status, flags, &mut ru) };
        if r != pid {
            return None;
        }
        let secs = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
        let usage = Usage {
            // Linux counts ru_maxrss in kibibytes.
            peak_rss_bytes: ru.ru_maxrss.max(0) as u64 * 1024,
            cpu_s: secs(ru.ru_utime) + secs(ru.ru_stime),
            wall_s: self.started.elapsed().as_secs_f64(),
        };
        Some((ExitStatus::from_raw(status), usage))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_child_is_reaped_with_its_usage() {
        let mut cmd = Command::new("sh");
        cmd.arg("-c").arg("exit 3");
        let mut d = Daemon::spawn(&mut cmd).unwrap();
        let until = Instant::now() + Duration::from_secs(30);
        while d.try_exit().is_none() && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(10));
        }
        assert_eq!(d.try_exit().unwrap().code(), Some(3));
        let u = d.usage().unwrap();
        assert!(u.peak_rss_bytes > 100_000, "{u:?}");
        assert!(u.wall_s > 0.0 && u.cpu_s >= 0.0, "{u:?}");
        // Stopping an exited daemon signals nothing and keeps its status.
        assert_eq!(d.stop(Duration::from_secs(1)).unwrap().code(), Some(3));
    }

    #[test]
    fn a_child_that_ignores_sigterm_is_killed() {
        let mut cmd = Command::new("sh");
        cmd.arg("-c").arg("trap '' TERM; sleep 30");
        let mut d = Daemon::spawn(&mut cmd).unwrap();
        std::thread::sleep(Duration::from_millis(200));
        let st = d.stop(Duration::from_millis(300)).unwrap();
        assert_eq!(st.signal(), Some(libc::SIGKILL));
        assert!(d.usage().is_some());
    }
}
