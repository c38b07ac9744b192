// Embeds gym's MJCF files (installed by scripts/setup.sh) and OpenBLAS's path, compiles proto/
// with protox (no protoc on a fresh machine) and gives this crate's own test binaries an rpath
// to libmujoco.
use std::path::PathBuf;

fn compile_protos() {
    let root = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap()).join("../proto");
    let file = root.join("dpail/v1/learner.proto");
    println!("cargo::rerun-if-changed={}", file.display());
    let fds = protox::compile([&file], [&root]).unwrap_or_else(|e| panic!("{e}"));
    // Server reflection serves this descriptor set, so stock clients need no .proto file.
    let out = PathBuf::from(std::env::var("OUT_DIR").unwrap());
    std::fs::write(
        out.join("dpail_descriptor.bin"),
        prost::Message::encode_to_vec(&fds),
    )
    .unwrap();
    tonic_prost_build::configure()
        .compile_fds(fds)
        .unwrap_or_else(|e| panic!("generating gRPC code: {e}"));
}

fn main() {
    compile_protos();
    println!("cargo::rerun-if-env-changed=DPAIL_ASSETS_DIR");
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    let assets = std::env::var("DPAIL_ASSETS_DIR")
        .map(PathBuf::from)
        .unwrap_or_default();
    for name in ["half_cheetah.xml", "walker2d.xml", "ant.xml"] {
        let path = assets.join(name);
        if !path.is_file() {
            panic!(
                "MJCF asset {} not found (DPAIL_ASSETS_DIR={}). Run scripts/setup.sh first.",
                name,
                assets.display()
            );
        }
        println!("cargo::rerun-if-changed={}", path.display());
    }
    println!(
        "cargo::rustc-env=DPAIL_EMBEDDED_ASSETS={}",
        assets.display()
    );
    // The model loads OpenBLAS at run time from here (and runs without it where it is absent).
    println!("cargo::rerun-if-env-changed=DPAIL_OPENBLAS_DIR");
    let openblas = std::env::var("DPAIL_OPENBLAS_DIR").unwrap_or_default();
    println!(
        "cargo::rustc-env=DPAIL_OPENBLAS_LIB={}",
        PathBuf::from(openblas)
            .join("libscipy_openblas.so")
            .display()
    );
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
