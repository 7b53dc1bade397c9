//! Build script shared by every package whose binaries or tests link MuJoCo: records the folder of
//! libmujoco.so (set by .cargo/config.toml, unpacked by scripts/setup-mujoco.sh) as an rpath, so
//! the binaries run without LD_LIBRARY_PATH.
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
