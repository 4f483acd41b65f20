//! Replay memory: a ring buffer of transitions `(s, a, r, s', done)`, sampled uniformly.
//!
//! Flat `f32` arrays (no per-transition allocation); at Table III's capacity of 10⁶ it holds
//! about 100 MB. It saves to and loads from a little-endian binary file for resumable training.

use crate::policy::OBS_LEN;
use rand::Rng;
use std::io::{Read, Write};
use std::path::Path;

/// Errors reading or writing a saved replay memory.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The file could not be read or written.
    #[error("replay memory {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The file is not a replay memory of this layout.
    #[error("replay memory {path}: {why}")]
    Format {
        /// The file.
        path: String,
        /// What is wrong.
        why: String,
    },
}

const MAGIC: &[u8; 8] = b"RLXRPL01";

/// The replay memory.
#[derive(Clone, Debug, PartialEq)]
pub struct Replay {
    capacity: usize,
    len: usize,
    next: usize,
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    action: Vec<u8>,
    reward: Vec<f32>,
    done: Vec<u8>,
}

/// A sampled minibatch, in flat row-major arrays (reused between samples).
#[derive(Clone, Debug, Default)]
pub struct Minibatch {
    /// `B x OBS_LEN` observations.
    pub obs: Vec<f32>,
    /// `B x OBS_LEN` next observations.
    pub next_obs: Vec<f32>,
    /// `B` actions.
    pub action: Vec<usize>,
    /// `B` rewards.
    pub reward: Vec<f32>,
    /// `B` terminal flags (1.0 = the episode ended there: no bootstrap).
    pub done: Vec<f32>,
}

impl Replay {
    /// An empty memory holding at most `capacity` (>= 1) transitions.
    pub fn new(capacity: usize) -> Replay {
        let capacity = capacity.max(1);
        Replay {
            capacity,
            len: 0,
            next: 0,
            obs: Vec::new(),
            next_obs: Vec::new(),
            action: Vec::new(),
            reward: Vec::new(),
            done: Vec::new(),
        }
    }

    /// Transitions held.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether it is empty.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Its capacity.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Stores one transition, overwriting the oldest when full. `done` is true only for a real
    /// terminal state (not for a cut-off that should still bootstrap).
    pub fn push(
        &mut self,
        obs: &[f32; OBS_LEN],
        action: usize,
        reward: f32,
        next_obs: &[f32; OBS_LEN],
        done: bool,
    ) {
        let i = self.next;
        if i == self.obs.len() / OBS_LEN {
            // Still growing: memory is allocated as it fills, not all at once.
            self.obs.extend_from_slice(obs);
            self.next_obs.extend_from_slice(next_obs);
            self.action.push(action as u8);
            self.reward.push(reward);
            self.done.push(done as u8);
        } else {
            self.obs[i * OBS_LEN..(i + 1) * OBS_LEN].copy_from_slice(obs);
            self.next_obs[i * OBS_LEN..(i + 1) * OBS_LEN].copy_from_slice(next_obs);
            self.action[i] = action as u8;
            self.reward[i] = reward;
            self.done[i] = done as u8;
        }
        self.next = (i + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    /// Transition `i` (storage order): observation, action, reward, next observation, done.
    #[cfg(test)]
    pub(crate) fn get(&self, i: usize) -> (&[f32], usize, f32, &[f32], bool) {
        let o = i * OBS_LEN..(i + 1) * OBS_LEN;
        (
            &self.obs[o.clone()],
            self.action[i] as usize,
            self.reward[i],
            &self.next_obs[o],
            self.done[i] != 0,
        )
    }

    /// Samples `b` transitions uniformly with replacement into `out`.
    pub fn sample(&self, rng: &mut impl Rng, b: usize, out: &mut Minibatch) {
        out.obs.clear();
        out.next_obs.clear();
        out.action.clear();
        out.reward.clear();
        out.done.clear();
        if self.len == 0 {
            return;
        }
        for _ in 0..b {
            let i = rng.random_range(0..self.len);
            out.obs
                .extend_from_slice(&self.obs[i * OBS_LEN..(i + 1) * OBS_LEN]);
            out.next_obs
                .extend_from_slice(&self.next_obs[i * OBS_LEN..(i + 1) * OBS_LEN]);
            out.action.push(self.action[i] as usize);
            out.reward.push(self.reward[i]);
            out.done.push(self.done[i] as f32);
        }
    }

    /// Writes the memory to `path` (through a temporary file and a rename).
    pub fn save(&self, path: &Path) -> Result<(), ReplayError> {
        let io = |source| ReplayError::Io {
            path: path.display().to_string(),
            source,
        };
        let tmp = path.with_extension("tmp");
        let mut f = std::io::BufWriter::new(std::fs::File::create(&tmp).map_err(io)?);
        let mut w = |b: &[u8]| f.write_all(b).map_err(io);
        w(MAGIC)?;
        for v in [OBS_LEN, self.capacity, self.len, self.next] {
            w(&(v as u64).to_le_bytes())?;
        }
        for x in self.obs.iter().chain(&self.next_obs).chain(&self.reward) {
            w(&x.to_le_bytes())?;
        }
        w(&self.action)?;
        w(&self.done)?;
        f.into_inner()
            .map_err(|e| io(e.into_error()))?
            .sync_all()
            .map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)
    }

    /// Reads a memory written by [`Replay::save`].
    pub fn load(path: &Path) -> Result<Replay, ReplayError> {
        let p = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|source| ReplayError::Io {
            path: p.clone(),
            source,
        })?;
        let bad = |why: String| ReplayError::Format {
            path: p.clone(),
            why,
        };
        let mut r: &[u8] = &bytes;
        let mut magic = [0u8; 8];
        r.read_exact(&mut magic)
            .map_err(|_| bad("truncated header".into()))?;
        if &magic != MAGIC {
            return Err(bad("not a relax replay memory (bad magic)".into()));
        }
        let mut u = || -> Result<usize, ReplayError> {
            let mut b = [0u8; 8];
            r.read_exact(&mut b)
                .map_err(|_| bad("truncated header".into()))?;
            Ok(u64::from_le_bytes(b) as usize)
        };
        let (obs_len, capacity, len, next) = (u()?, u()?, u()?, u()?);
        if obs_len != OBS_LEN {
            return Err(bad(format!(
                "observation length {obs_len}, this build uses {OBS_LEN}"
            )));
        }
        if capacity == 0 || len > capacity || next >= capacity || (len < capacity && next != len) {
            return Err(bad(format!(
                "inconsistent header (capacity {capacity}, len {len}, next {next})"
            )));
        }
        let body = &bytes[8 + 32..];
        let floats = len * (2 * OBS_LEN + 1);
        if body.len() != floats * 4 + 2 * len {
            return Err(bad(format!(
                "{} bytes of data for {len} transitions (expected {})",
                body.len(),
                floats * 4 + 2 * len
            )));
        }
        let f: Vec<f32> = body[..floats * 4]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        let n = len * OBS_LEN;
        let action = body[floats * 4..floats * 4 + len].to_vec();
        if let Some(a) = action
            .iter()
            .find(|&&a| a as usize >= crate::policy::ACTIONS)
        {
            return Err(bad(format!("action {a} out of range")));
        }
        Ok(Replay {
            capacity,
            len,
            next,
            obs: f[..n].to_vec(),
            next_obs: f[n..2 * n].to_vec(),
            reward: f[2 * n..].to_vec(),
            action,
            done: body[floats * 4 + len..].to_vec(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn o(v: f32) -> [f32; OBS_LEN] {
        [v; OBS_LEN]
    }

    #[test]
    fn ring_overwrites_the_oldest_and_samples_what_it_holds() {
        let mut r = Replay::new(3);
        for k in 0..5 {
            r.push(
                &o(k as f32),
                k % 8,
                k as f32 * 10.0,
                &o(k as f32 + 0.5),
                k == 4,
            );
        }
        assert_eq!(r.len(), 3);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut mb = Minibatch::default();
        r.sample(&mut rng, 50, &mut mb);
        assert_eq!(mb.action.len(), 50);
        for i in 0..50 {
            let s = mb.obs[i * OBS_LEN];
            // only transitions 2, 3, 4 remain, each consistent across its fields
            assert!([2.0, 3.0, 4.0].contains(&s), "{s}");
            assert_eq!(mb.reward[i], s * 10.0);
            assert_eq!(mb.next_obs[i * OBS_LEN], s + 0.5);
            assert_eq!(mb.action[i], s as usize);
            assert_eq!(mb.done[i], (s == 4.0) as u8 as f32);
        }
    }

    #[test]
    fn save_load_round_trip_and_corruption_is_named() {
        let dir = std::env::temp_dir().join(format!("relax-replay-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("replay.bin");
        let mut r = Replay::new(4);
        for k in 0..6 {
            r.push(&o(k as f32), k % 8, -(k as f32), &o(1.0), k % 2 == 0);
        }
        r.save(&path).unwrap();
        assert_eq!(Replay::load(&path).unwrap(), r);
        // truncated
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 3]).unwrap();
        let e = Replay::load(&path).unwrap_err().to_string();
        assert!(
            e.contains("replay.bin") && e.contains("bytes of data"),
            "{e}"
        );
        std::fs::write(&path, b"hello").unwrap();
        assert!(
            Replay::load(&path)
                .unwrap_err()
                .to_string()
                .contains("header")
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
