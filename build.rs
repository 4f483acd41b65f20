//! Link options for relax's binaries.

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-env-changed=RELAX_NO_RELR");
    let os = std::env::var("CARGO_CFG_TARGET_OS").unwrap_or_default();
    let env = std::env::var("CARGO_CFG_TARGET_ENV").unwrap_or_default();
    // Pack the relative relocations (DT_RELR): a position-independent Rust binary of this size
    // carries 1.6 MB of them, which the loader reads at start and which then stay resident for
    // the whole flight. Packed they take 16 kB; measured, relaxd's peak RSS falls by 2-3 MB.
    // Needs glibc 2.36 (Debian 12, Raspberry Pi OS Bookworm) where the binary runs, and GNU ld
    // 2.38 or lld where it is linked (an older ld ignores the option with a warning).
    // RELAX_NO_RELR=1 builds without it, for an older target glibc.
    if os == "linux" && env == "gnu" && std::env::var_os("RELAX_NO_RELR").is_none() {
        println!("cargo:rustc-link-arg-bins=-Wl,-z,pack-relative-relocs");
    }
}
