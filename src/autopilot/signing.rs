//! MAVLink 2 message signing, without I/O and without a clock of its own.
//!
//! A signed frame has incompatibility flag 0x01 and a 13-byte trailer after its CRC: `link_id`
//! (1 byte), a 48-bit little-endian timestamp (units of 10 µs since 2015-01-01 00:00 UTC) and
//! the first 6 bytes of SHA-256(key + STX + header + payload + CRC + link_id + timestamp).
//!
//! The mavlink crate's own `SigningData` reads `SystemTime::now()` inside, which would break the
//! sans-IO cores and lockstep determinism; here the caller passes `now` (a [`Timestamp`]) and a
//! [`SigningEpoch`] fixed once: the wall clock at start-up on the drone, a constant in lockstep.
//!
//! - [`Signer`]: signs frames, each timestamp greater than the last.
//! - [`Verifier`]: checks a received frame's signature and that its timestamp is fresh: greater
//!   than the last one of its stream (link id, system, component), and for a new stream not more
//!   than a minute older than the newest timestamp accepted.
//! - [`SigningKey`] and its file (64 hex digits or 32 raw bytes, readable by its owner only).
//! - [`SigningOptions`]: the `autopilot.signing` section of the configuration.

use crate::time::Timestamp;
use mavlink::Message;
use mavlink::dialects::common::MavMessage;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Bytes in a secret key.
pub const KEY_LEN: usize = 32;
/// Bytes in the signature trailer (link id, timestamp, signature).
pub const TRAILER_LEN: usize = 13;
const STX_V2: u8 = 0xFD;
const IFLAG_SIGNED: u8 = 0x01;
const IFLAG_SYSID32: u8 = 0x02;
/// 2015-01-01 00:00:00 UTC, seconds since the Unix epoch: MAVLink's signing epoch.
pub const MAVLINK_EPOCH_UNIX_S: u64 = 1_420_070_400;
/// A minute in timestamp units (10 µs).
const MINUTE_TICKS: u64 = 6_000_000;
const TICKS_MASK: u64 = (1 << 48) - 1;

/// The default key file, in relaxd's state directory (systemd's `StateDirectory=relaxd`).
pub const DEFAULT_KEY_FILE: &str = "/var/lib/relaxd/mavlink-signing.key";

/// `[autopilot.signing]`: MAVLink 2 signing on the autopilot link.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SigningOptions {
    /// Sign every frame relaxd sends, install the key on PX4 with SETUP_SIGNING, and obey only
    /// correctly signed commands to relaxd's own component. Off by default.
    pub enabled: bool,
    /// The secret key: 64 hex digits on one line, or 32 raw bytes; readable by its owner only.
    /// `relaxd signing-key --out FILE` makes one.
    pub key_file: PathBuf,
    /// The link id in relaxd's signatures (0-255): tells relaxd's streams apart from those of
    /// other links that share the key.
    pub link_id: u8,
    /// Accept PX4's unsigned telemetry. A PX4 built without signing (the v1.16 SITL bundle has
    /// no MAV_SIGN_CFG) answers unsigned; commands to relaxd must be signed either way.
    pub allow_unsigned_from_autopilot: bool,
}

impl Default for SigningOptions {
    fn default() -> Self {
        SigningOptions {
            enabled: false,
            key_file: PathBuf::from(DEFAULT_KEY_FILE),
            link_id: 0,
            allow_unsigned_from_autopilot: true,
        }
    }
}

impl SigningOptions {
    /// Problems with the values, each naming its key under `autopilot.signing`. The key file
    /// itself is read at start-up ([`load_key_file`]).
    pub fn problems(&self) -> Vec<String> {
        let mut p = Vec::new();
        if self.key_file.as_os_str().is_empty() {
            p.push("autopilot.signing.key_file must name a file".into());
        }
        p
    }
}

/// A 32-byte MAVLink signing key. Its `Debug` does not show it.
#[derive(Clone, PartialEq, Eq)]
pub struct SigningKey([u8; KEY_LEN]);

impl std::fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SigningKey(..)")
    }
}

impl SigningKey {
    /// A key from its bytes.
    pub const fn from_bytes(bytes: [u8; KEY_LEN]) -> Self {
        SigningKey(bytes)
    }

    /// The key's bytes.
    pub fn bytes(&self) -> &[u8; KEY_LEN] {
        &self.0
    }

    /// The all-zero key, which SETUP_SIGNING uses to switch signing off.
    pub fn is_zero(&self) -> bool {
        self.0.iter().all(|&b| b == 0)
    }

    /// A key file's content: 64 hex digits (surrounding whitespace allowed), or exactly 32
    /// raw bytes.
    pub fn parse(data: &[u8]) -> Result<Self, String> {
        if let Ok(text) = std::str::from_utf8(data) {
            let t = text.trim();
            if t.len() == 2 * KEY_LEN && t.bytes().all(|b| b.is_ascii_hexdigit()) {
                let mut k = [0u8; KEY_LEN];
                for (i, b) in k.iter_mut().enumerate() {
                    *b = u8::from_str_radix(&t[2 * i..2 * i + 2], 16).expect("hex digits");
                }
                return Ok(SigningKey(k));
            }
        }
        if data.len() == KEY_LEN {
            let mut k = [0u8; KEY_LEN];
            k.copy_from_slice(data);
            return Ok(SigningKey(k));
        }
        Err(format!(
            "not a key: expected 64 hex digits on one line or 32 raw bytes, found {} bytes",
            data.len()
        ))
    }

    /// The key as 64 lowercase hex digits.
    pub fn to_hex(&self) -> String {
        self.0.iter().map(|b| format!("{b:02x}")).collect()
    }

    /// A fresh key from the operating system's random source (getrandom(2)).
    pub fn generate() -> std::io::Result<Self> {
        let mut k = [0u8; KEY_LEN];
        let mut filled = 0;
        while filled < KEY_LEN {
            // SAFETY: the pointer and length describe the unfilled tail of `k`.
            let n = unsafe {
                libc::getrandom(
                    k[filled..].as_mut_ptr().cast(),
                    KEY_LEN - filled,
                    0 as libc::c_uint,
                )
            };
            if n < 0 {
                let e = std::io::Error::last_os_error();
                if e.kind() == std::io::ErrorKind::Interrupted {
                    continue;
                }
                return Err(e);
            }
            filled += n as usize;
        }
        Ok(SigningKey(k))
    }
}

/// Why a key file cannot be used. Names the file.
#[derive(Debug, thiserror::Error)]
#[error("MAVLink signing key file {}: {why}", path.display())]
pub struct KeyFileError {
    /// The file.
    pub path: PathBuf,
    /// What is wrong with it.
    pub why: String,
}

/// Reads a key file: it must exist, be a regular file readable by its owner only (no group or
/// other permission bits) and hold one key ([`SigningKey::parse`]).
pub fn load_key_file(path: &Path) -> Result<SigningKey, KeyFileError> {
    let err = |why: String| KeyFileError {
        path: path.to_path_buf(),
        why,
    };
    let meta = std::fs::metadata(path).map_err(|e| {
        err(if e.kind() == std::io::ErrorKind::NotFound {
            "does not exist (make one with `relaxd signing-key --out FILE`)".into()
        } else {
            format!("cannot be read: {e}")
        })
    })?;
    if !meta.is_file() {
        return Err(err("is not a regular file".into()));
    }
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = meta.permissions().mode() & 0o777;
        if mode & 0o077 != 0 {
            return Err(err(format!(
                "is readable by others (mode {mode:04o}): chmod 600 it"
            )));
        }
    }
    let data = std::fs::read(path).map_err(|e| err(format!("cannot be read: {e}")))?;
    SigningKey::parse(&data).map_err(err)
}

/// Writes a new key file: 64 hex digits and a newline, mode 0600. Refuses to overwrite a file.
pub fn write_key_file(path: &Path, key: &SigningKey) -> std::io::Result<()> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(path)?;
    writeln!(f, "{}", key.to_hex())?;
    f.sync_all()
}

/// Where [`Timestamp::ZERO`] is in signing time (10 µs units since 2015-01-01 00:00 UTC).
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct SigningEpoch {
    ticks_at_zero: u64,
}

impl SigningEpoch {
    /// The epoch lockstep runs use (2026-01-01 00:00 UTC), so that a run signs the same bytes
    /// every time.
    pub const LOCKSTEP: SigningEpoch = SigningEpoch::from_unix_us(1_767_225_600_000_000);

    /// From signing time at `Timestamp::ZERO`.
    pub const fn from_ticks(ticks_at_zero: u64) -> Self {
        SigningEpoch { ticks_at_zero }
    }

    /// From the Unix time (microseconds) at `Timestamp::ZERO`; before 2015 counts as 2015.
    pub const fn from_unix_us(unix_us: u64) -> Self {
        SigningEpoch {
            ticks_at_zero: unix_us.saturating_sub(MAVLINK_EPOCH_UNIX_S * 1_000_000) / 10,
        }
    }

    /// Signing time at `now`.
    pub fn ticks(&self, now: Timestamp) -> u64 {
        (self.ticks_at_zero + now.as_micros() / 10) & TICKS_MASK
    }
}

/// The 6-byte signature over `signed` (the frame from its STX through the timestamp).
pub fn signature(key: &SigningKey, signed: &[u8]) -> [u8; 6] {
    let mut h = Sha256::new();
    h.update(key.bytes());
    h.update(signed);
    let d = h.finalize();
    let mut s = [0u8; 6];
    s.copy_from_slice(&d[..6]);
    s
}

/// Header length of a MAVLink 2 frame with these incompatibility flags (after the STX).
fn header_len(flags: u8) -> usize {
    if flags & IFLAG_SYSID32 != 0 { 12 } else { 9 }
}

/// Signs MAVLink 2 frames for one link.
#[derive(Debug, Clone)]
pub struct Signer {
    key: SigningKey,
    link_id: u8,
    epoch: SigningEpoch,
    last: u64,
}

impl Signer {
    /// A signer with `key`, writing `link_id`, its clock `epoch` + `now`.
    pub fn new(key: SigningKey, link_id: u8, epoch: SigningEpoch) -> Self {
        Signer {
            key,
            link_id,
            epoch,
            last: 0,
        }
    }

    /// The key.
    pub fn key(&self) -> &SigningKey {
        &self.key
    }

    /// The timestamp for a frame sent at `now`: the clock, or one more than the last one when
    /// several frames go out within 10 µs (a receiver refuses a repeated timestamp).
    pub fn timestamp(&mut self, now: Timestamp) -> u64 {
        let t = self.epoch.ticks(now).max(self.last + 1) & TICKS_MASK;
        self.last = t;
        t
    }

    /// Signs the one unsigned MAVLink 2 frame at `frame[start..]`: sets the signed flag,
    /// recomputes the CRC (it covers the flags) and appends the trailer. A MAVLink 1 or already
    /// signed frame is left as it is.
    pub fn sign(&mut self, now: Timestamp, frame: &mut Vec<u8>, start: usize) {
        let f = &mut frame[start..];
        if f.len() < 12 || f[0] != STX_V2 || f[2] & IFLAG_SIGNED != 0 {
            return;
        }
        let hl = header_len(f[2]);
        let id_at = hl - 2;
        let msg_id = u32::from_le_bytes([f[id_at], f[id_at + 1], f[id_at + 2], 0]);
        let crc_at = 1 + hl + f[1] as usize;
        f[2] |= IFLAG_SIGNED;
        let crc = mavlink::calculate_crc(&f[1..crc_at], MavMessage::extra_crc(msg_id));
        f[crc_at..crc_at + 2].copy_from_slice(&crc.to_le_bytes());
        let ts = self.timestamp(now);
        frame.push(self.link_id);
        frame.extend_from_slice(&ts.to_le_bytes()[..6]);
        let sig = signature(&self.key, &frame[start..]);
        frame.extend_from_slice(&sig);
    }
}

/// What a received frame's signature says.
#[derive(Copy, Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum SignatureCheck {
    /// Not signed (or MAVLink 1).
    Unsigned,
    /// Not checked: no key is set, or the frame came without its bytes.
    Unverified,
    /// Signed with the key, with a fresh timestamp.
    Valid,
    /// Signed, but not with the key (or damaged).
    BadSignature,
    /// Correctly signed, but its timestamp is not newer than the last of its stream.
    Replayed,
    /// Correctly signed, a new stream, but more than a minute older than the newest timestamp.
    Stale,
}

impl SignatureCheck {
    /// Whether the frame may be obeyed on a signed link.
    pub fn valid(self) -> bool {
        self == SignatureCheck::Valid
    }

    /// A few words for the log.
    pub fn reason(self) -> &'static str {
        match self {
            SignatureCheck::Unsigned => "unsigned",
            SignatureCheck::Unverified => "signature not verified",
            SignatureCheck::Valid => "valid signature",
            SignatureCheck::BadSignature => "bad signature",
            SignatureCheck::Replayed => "replayed timestamp",
            SignatureCheck::Stale => "timestamp over a minute old",
        }
    }
}

/// Checks received frames against one key.
#[derive(Debug, Clone)]
pub struct Verifier {
    key: SigningKey,
    /// The last accepted timestamp of each (link id, system, component).
    streams: BTreeMap<(u8, u32, u8), u64>,
    newest: u64,
}

impl Verifier {
    /// A verifier for `key` that has seen no stream yet.
    pub fn new(key: SigningKey) -> Self {
        Verifier {
            key,
            streams: BTreeMap::new(),
            newest: 0,
        }
    }

    /// The newest timestamp accepted so far (0 before the first).
    pub fn newest(&self) -> u64 {
        self.newest
    }

    /// Checks one whole frame (`raw`, STX through the trailer). A valid frame advances its
    /// stream; any other verdict changes nothing.
    pub fn check(&mut self, raw: &[u8]) -> SignatureCheck {
        if raw.len() < 1 + 9 + 2 + TRAILER_LEN || raw[0] != STX_V2 || raw[2] & IFLAG_SIGNED == 0 {
            return SignatureCheck::Unsigned;
        }
        let n = raw.len();
        let (signed, sig) = raw.split_at(n - 6);
        if signature(&self.key, signed) != sig {
            return SignatureCheck::BadSignature;
        }
        let link_id = raw[n - TRAILER_LEN];
        let mut ts_bytes = [0u8; 8];
        ts_bytes[..6].copy_from_slice(&raw[n - 12..n - 6]);
        let ts = u64::from_le_bytes(ts_bytes);
        let (sys, comp) = if raw[2] & IFLAG_SYSID32 != 0 {
            (u32::from_le_bytes([raw[5], raw[6], raw[7], raw[8]]), raw[9])
        } else {
            (raw[5] as u32, raw[6])
        };
        let stream = (link_id, sys, comp);
        match self.streams.get(&stream) {
            Some(&last) if ts <= last => return SignatureCheck::Replayed,
            None if ts + MINUTE_TICKS < self.newest => return SignatureCheck::Stale,
            _ => {}
        }
        self.streams.insert(stream, ts);
        self.newest = self.newest.max(ts);
        SignatureCheck::Valid
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autopilot::wire::{Deframer, encode};
    use mavlink::MavHeader;
    use mavlink::dialects::common::*;

    fn key(b: u8) -> SigningKey {
        SigningKey::from_bytes([b; KEY_LEN])
    }

    fn hb() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    fn header(sys: u32, comp: u8, seq: u8) -> MavHeader {
        MavHeader {
            system_id: sys,
            component_id: comp,
            sequence: seq,
        }
    }

    fn signed(signer: &mut Signer, now: Timestamp, h: MavHeader) -> Vec<u8> {
        let mut f = Vec::new();
        encode(h, &hb(), &mut f);
        signer.sign(now, &mut f, 0);
        f
    }

    /// A signature computed independently twice: by pymavlink 2.4.50 (`MAVLink(srcSystem=42,
    /// srcComponent=191)`, seq 3, `signing.secret_key = bytes(range(32))`, `link_id = 7`,
    /// `timestamp = 100_000_000`, a HEARTBEAT(18, 8, 0, 0, 4, 3) packed), and by hand: the frame
    /// assembled byte by byte, the hash with sha2 over the specification's concatenation.
    #[test]
    fn known_vector_matches_pymavlink_and_a_hand_assembled_frame() {
        const PYMAVLINK: &str =
            "fd090100032abf000000000000001208000403bd600700e1f505000033000e8c4a22";
        let k = SigningKey::from_bytes(std::array::from_fn(|i| i as u8));
        // Signing time 1000 s after 2015-01-01: 100_000_000 ticks.
        let epoch = SigningEpoch::from_ticks(100_000_000);
        let mut s = Signer::new(k.clone(), 7, epoch);
        let ours = signed(&mut s, Timestamp::ZERO, header(42, 191, 3));

        // HEARTBEAT payload: custom_mode u32, type, autopilot, base_mode, system_status,
        // mavlink_version; trailing zeros are truncated in MAVLink 2.
        let payload = [0u8, 0, 0, 0, 18, 8, 0, 4, 3];
        let mut f = vec![0xFD, payload.len() as u8, 0x01, 0x00, 3, 42, 191, 0, 0, 0];
        f.extend_from_slice(&payload);
        let crc = mavlink::calculate_crc(&f[1..], 50);
        f.extend_from_slice(&crc.to_le_bytes());
        f.push(7);
        f.extend_from_slice(&100_000_000u64.to_le_bytes()[..6]);
        let mut h = Sha256::new();
        h.update((0u8..32).collect::<Vec<u8>>());
        h.update(&f);
        let digest = h.finalize();
        f.extend_from_slice(&digest[..6]);
        assert_eq!(ours, f);
        let hex: String = ours.iter().map(|b| format!("{b:02x}")).collect();
        assert_eq!(hex, PYMAVLINK);

        let mut v = Verifier::new(k);
        assert_eq!(v.check(&f), SignatureCheck::Valid);
        // The deframer still decodes it, and counts it as signed.
        let mut d = Deframer::new();
        d.push(&f);
        let fr = d.next_frame().unwrap().unwrap();
        assert_eq!(fr.header, header(42, 191, 3));
        assert_eq!(fr.raw, &f[..]);
        assert_eq!(d.stats().signed, 1);
    }

    #[test]
    fn timestamps_rise_within_one_tick() {
        let mut s = Signer::new(key(1), 0, SigningEpoch::LOCKSTEP);
        let t = Timestamp::from_micros(5);
        let a = s.timestamp(t);
        let b = s.timestamp(t);
        assert_eq!(b, a + 1);
        assert!(s.timestamp(Timestamp::from_micros(1000)) > b);
    }

    #[test]
    fn replayed_frame_is_refused() {
        let mut s = Signer::new(key(1), 0, SigningEpoch::LOCKSTEP);
        let mut v = Verifier::new(key(1));
        let a = signed(&mut s, Timestamp::from_micros(100), header(1, 1, 0));
        let b = signed(&mut s, Timestamp::from_micros(200), header(1, 1, 1));
        assert_eq!(v.check(&a), SignatureCheck::Valid);
        assert_eq!(v.check(&b), SignatureCheck::Valid);
        assert_eq!(v.check(&a), SignatureCheck::Replayed);
        assert_eq!(v.check(&b), SignatureCheck::Replayed);
        // Another component is another stream.
        let c = signed(&mut s, Timestamp::from_micros(150), header(1, 2, 0));
        assert_eq!(v.check(&c), SignatureCheck::Valid);
    }

    #[test]
    fn new_stream_a_minute_older_than_the_newest_is_refused() {
        let mut v = Verifier::new(key(1));
        let mut now = Signer::new(key(1), 0, SigningEpoch::LOCKSTEP);
        let newest = signed(&mut now, Timestamp::from_secs_f64(61.0), header(1, 1, 0));
        assert_eq!(v.check(&newest), SignatureCheck::Valid);
        // Link 1's clock 59.5 s behind: accepted; link 2's 60.5 s behind: refused.
        let mut late = Signer::new(key(1), 1, SigningEpoch::LOCKSTEP);
        let f = signed(&mut late, Timestamp::from_secs_f64(1.5), header(1, 1, 0));
        assert_eq!(v.check(&f), SignatureCheck::Valid);
        let mut old = Signer::new(key(1), 2, SigningEpoch::LOCKSTEP);
        let f = signed(&mut old, Timestamp::from_secs_f64(0.5), header(1, 1, 0));
        assert_eq!(v.check(&f), SignatureCheck::Stale);
    }

    #[test]
    fn wrong_key_damage_and_unsigned_are_refused() {
        let mut s = Signer::new(key(2), 0, SigningEpoch::LOCKSTEP);
        let mut v = Verifier::new(key(1));
        let f = signed(&mut s, Timestamp::from_micros(10), header(1, 1, 0));
        assert_eq!(v.check(&f), SignatureCheck::BadSignature);
        let mut s = Signer::new(key(1), 0, SigningEpoch::LOCKSTEP);
        let mut f = signed(&mut s, Timestamp::from_micros(10), header(1, 1, 0));
        let n = f.len();
        f[n - 8] ^= 1; // the timestamp: the signature no longer matches
        assert_eq!(v.check(&f), SignatureCheck::BadSignature);
        let mut u = Vec::new();
        encode(header(1, 1, 0), &hb(), &mut u);
        assert_eq!(v.check(&u), SignatureCheck::Unsigned);
        assert_eq!(v.newest(), 0, "nothing refused moves the clock");
    }

    #[test]
    fn key_file_formats_and_permissions() {
        let dir = std::env::temp_dir().join(format!("relax-signing-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let k = SigningKey::generate().unwrap();
        assert_ne!(k, SigningKey::generate().unwrap());
        let hex = dir.join("hex.key");
        write_key_file(&hex, &k).unwrap();
        assert_eq!(load_key_file(&hex).unwrap(), k);
        assert!(write_key_file(&hex, &k).is_err(), "never overwrites");
        use std::os::unix::fs::PermissionsExt;
        let raw = dir.join("raw.key");
        std::fs::write(&raw, k.bytes()).unwrap();
        std::fs::set_permissions(&raw, std::fs::Permissions::from_mode(0o600)).unwrap();
        assert_eq!(load_key_file(&raw).unwrap(), k);
        std::fs::set_permissions(&raw, std::fs::Permissions::from_mode(0o640)).unwrap();
        let e = load_key_file(&raw).unwrap_err().to_string();
        assert!(
            e.contains("raw.key") && e.contains("readable by others"),
            "{e}"
        );
        let short = dir.join("short.key");
        std::fs::write(&short, "abcd\n").unwrap();
        std::fs::set_permissions(&short, std::fs::Permissions::from_mode(0o600)).unwrap();
        let e = load_key_file(&short).unwrap_err().to_string();
        assert!(
            e.contains("short.key") && e.contains("64 hex digits"),
            "{e}"
        );
        let e = load_key_file(&dir.join("none.key"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("none.key") && e.contains("does not exist"),
            "{e}"
        );
        assert_eq!(format!("{k:?}"), "SigningKey(..)");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
