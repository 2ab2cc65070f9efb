use std::path::PathBuf;
fn main() {
    let fds = protox::compile(["onnx.proto3"], ["."]).unwrap();
    let out = PathBuf::from(std::env::var("OUT_DIR").unwrap());
    let plain = out.join("plain");
    let byt = out.join("bytes");
    std::fs::create_dir_all(&plain).unwrap();
    std::fs::create_dir_all(&byt).unwrap();
    prost_build::Config::new().out_dir(&plain).compile_fds(fds.clone()).unwrap();
    prost_build::Config::new().out_dir(&byt).bytes(["."]).compile_fds(fds).unwrap();
    println!("cargo:rerun-if-changed=onnx.proto3");
}
