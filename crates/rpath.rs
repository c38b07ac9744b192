// The build script of every crate whose binaries or tests step MuJoCo: they find libmujoco
// through an rpath to the folder mujoco-rs linked against (.cargo/config.toml sets it to
// scripts/setup.sh's .deps/mujoco), so nothing needs LD_LIBRARY_PATH.
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
    // A relocated install (the container image: bin/dpail beside lib/libmujoco.so.*) finds
    // it next to the executable; the loader tries the build's folder first.
    println!("cargo::rustc-link-arg=-Wl,-rpath,$ORIGIN/../lib");
}
