// The dpail binary and its integration tests load libmujoco from the folder mujoco-rs linked
// against, without LD_LIBRARY_PATH; the plots' font (installed by scripts/setup.sh) is
// embedded so pictures render the same on any machine.
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    println!("cargo::rerun-if-env-changed=DPAIL_ASSETS_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
    // A relocated install (the container image: bin/dpail beside lib/libmujoco.so.*) finds
    // it next to the executable; the loader tries the build's folder first.
    println!("cargo::rustc-link-arg=-Wl,-rpath,$ORIGIN/../lib");
    let assets = std::env::var("DPAIL_ASSETS_DIR").unwrap_or_default();
    let font = std::path::Path::new(&assets).join("DejaVuSans.ttf");
    if !font.is_file() {
        panic!(
            "plot font {} not found (DPAIL_ASSETS_DIR={assets}). Run scripts/setup.sh first.",
            font.display()
        );
    }
    println!("cargo::rerun-if-changed={}", font.display());
    println!("cargo::rustc-env=DPAIL_PLOT_FONT={}", font.display());
}
