// Embeds gym's MJCF files (installed by scripts/setup.sh) and gives this crate's test binaries
// an rpath to libmujoco, as crates/rpath.rs does for the others.
use std::path::PathBuf;

fn main() {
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
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
