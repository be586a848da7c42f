//! Links libzmq's `accept` calls to the server's guard
//! (`src/server/accept_guard.rs`) in every artifact that carries the server.

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    let server = std::env::var_os("CARGO_FEATURE_SERVER").is_some();
    let linux = std::env::var("CARGO_CFG_TARGET_OS").as_deref() == Ok("linux");
    if server && linux {
        println!("cargo:rustc-link-arg=-Wl,--wrap=accept");
    }
}
