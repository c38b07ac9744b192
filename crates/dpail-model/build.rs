// The model loads OpenBLAS at run time from the folder scripts/setup.sh installs it in (and
// runs without it where it is absent).
fn main() {
    println!("cargo::rerun-if-env-changed=DPAIL_OPENBLAS_DIR");
    let openblas = std::env::var("DPAIL_OPENBLAS_DIR").unwrap_or_default();
    println!(
        "cargo::rustc-env=DPAIL_OPENBLAS_LIB={}",
        std::path::PathBuf::from(openblas)
            .join("libscipy_openblas.so")
            .display()
    );
}
