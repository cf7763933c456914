//! Compiles `proto/pmp/v1/*.proto` with the vendored `protoc`, so no system install is needed.
fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protoc = protoc_bin_vendored::protoc_bin_path()?;
    // prost-build finds protoc through PROTOC.
    unsafe_set_protoc(&protoc);
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    tonic_prost_build::configure()
        .file_descriptor_set_path(out.join("pmp_v1_descriptor.bin"))
        // Embeddings as `bytes::Bytes`: a sampled batch is one buffer that its transitions
        // share, and a client decodes them without a copy per field (docs/performance.md,
        // "The replay's sample path").
        .bytes(".pmp.v1.Transition")
        .compile_protos(&["proto/pmp/v1/replay.proto", "proto/pmp/v1/learner.proto"], &["proto"])?;
    println!("cargo:rerun-if-changed=proto");
    Ok(())
}

#[allow(unsafe_code)]
fn unsafe_set_protoc(path: &std::path::Path) {
    // Build scripts run single threaded; nothing else reads the environment concurrently.
    unsafe { std::env::set_var("PROTOC", path) };
}
