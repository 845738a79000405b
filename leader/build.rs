//! With the cargo feature `bpg`: Rust bindings of the few x265 calls `src/bpg.rs` makes,
//! generated from the system's `x265.h` (Debian's libx265-dev), and the link to libx265.
//! Without it: nothing (the default build neither needs nor links x265).

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    #[cfg(feature = "bpg")]
    x265_bindings();
}

#[cfg(feature = "bpg")]
fn x265_bindings() {
    println!("cargo:rustc-link-lib=x265");
    let bindings = bindgen::Builder::default()
        .header_contents("bpg_x265.h", "#include <stdint.h>\n#include <x265.h>\n")
        .allowlist_function(
            "x265_(param_alloc|param_free|param_default_preset|param_parse|picture_alloc|\
             picture_init|picture_free|encoder_open_[0-9]+|encoder_encode|encoder_close)",
        )
        .allowlist_var("X265_(BUILD|CSP_I400|LOG_NONE)")
        .allowlist_type("X265_RC_METHODS")
        .generate()
        .unwrap_or_else(|e| {
            panic!(
                "the `bpg` feature needs x265's header (apt-get install libx265-dev) and \
                 libclang (libclang-dev): {e}"
            )
        });
    let mut text = bindings.to_string();
    // x265.h names its open call after the API build (a macro bindgen cannot follow).
    let open = text
        .split(|c: char| !(c.is_alphanumeric() || c == '_'))
        .find(|w| w.starts_with("x265_encoder_open_"))
        .expect("x265.h declares x265_encoder_open_<build>")
        .to_string();
    text.push_str(&format!("\npub use self::{open} as x265_encoder_open;\n"));
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    std::fs::write(out.join("x265.rs"), text).expect("OUT_DIR is writable");
}
