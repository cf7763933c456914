//! Embeds libtorch's library directory as an rpath so the unit tests run without
//! `LD_LIBRARY_PATH`; torch-sys reports the directory through its `links = "tch"` metadata.
fn main() {
    if let Ok(dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
}
