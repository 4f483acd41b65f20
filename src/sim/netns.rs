//! A private network namespace for one simulated flight: the calling thread (and every thread
//! and process it starts afterwards) gets its own loopback, so that a real PX4 SITL on its
//! standard ports, relaxd and the simulator can run beside other flights and nothing else on
//! the machine can send to them. Sockets opened before the switch stay in the machine's
//! namespace, which is how the simulator still relays the ground station's link outside.
//!
//! Needs CAP_SYS_ADMIN (root, or a user namespace); where that is not permitted the caller
//! falls back to separate PX4 instance ports.

use std::io;

/// Why a private namespace could not be made.
#[derive(Debug, thiserror::Error)]
pub enum NetnsError {
    /// unshare(CLONE_NEWNET) was refused (not root, or namespaces disabled).
    #[error("cannot make a private network namespace (unshare CLONE_NEWNET): {0}")]
    Unshare(io::Error),
    /// The new namespace's loopback could not be brought up.
    #[error("cannot bring up the loopback of the private network namespace: {0}")]
    Loopback(io::Error),
}

/// Moves the calling thread into a new network namespace and brings its loopback up. Call it
/// before starting threads that should stay outside.
pub fn isolate() -> Result<(), NetnsError> {
    // SAFETY: unshare only changes this thread's namespace membership.
    if unsafe { libc::unshare(libc::CLONE_NEWNET) } != 0 {
        return Err(NetnsError::Unshare(io::Error::last_os_error()));
    }
    loopback_up().map_err(NetnsError::Loopback)
}

fn loopback_up() -> io::Result<()> {
    // SAFETY: a plain datagram socket, closed below; the ifreq is zeroed and its name is a
    // NUL-terminated "lo", as SIOCGIFFLAGS/SIOCSIFFLAGS expect.
    unsafe {
        let fd = libc::socket(libc::AF_INET, libc::SOCK_DGRAM | libc::SOCK_CLOEXEC, 0);
        if fd < 0 {
            return Err(io::Error::last_os_error());
        }
        let mut req: libc::ifreq = std::mem::zeroed();
        for (d, s) in req.ifr_name.iter_mut().zip(b"lo\0") {
            *d = *s as libc::c_char;
        }
        let mut r = libc::ioctl(fd, libc::SIOCGIFFLAGS, &mut req);
        if r == 0 {
            req.ifr_ifru.ifru_flags |= (libc::IFF_UP | libc::IFF_RUNNING) as libc::c_short;
            r = libc::ioctl(fd, libc::SIOCSIFFLAGS, &req);
        }
        let err = io::Error::last_os_error();
        libc::close(fd);
        if r == 0 { Ok(()) } else { Err(err) }
    }
}
