use prost::Message;
mod plain {
    include!(concat!(env!("OUT_DIR"), "/plain/onnx.rs"));
}
mod byt {
    include!(concat!(env!("OUT_DIR"), "/bytes/onnx.rs"));
}
fn main() {
    let a: Vec<String> = std::env::args().collect();
    let (mode, path) = (a[1].as_str(), &a[2]);
    let t = std::time::Instant::now();
    match mode {
        "read" => {
            let buf = std::fs::read(path).unwrap();
            println!(
                "read {} bytes, sum-sample {}",
                buf.len(),
                buf.iter().step_by(4096).map(|&b| b as u64).sum::<u64>()
            );
        }
        "prost" => {
            let buf = std::fs::read(path).unwrap();
            let m = plain::ModelProto::decode(buf.as_slice()).unwrap();
            let g = m.graph.as_ref().unwrap();
            let raw: usize = g.initializer.iter().map(|t| t.raw_data.len()).sum();
            println!("initializers {} raw_data {} nodes {}", g.initializer.len(), raw, g.node.len());
        }
        "prost_drop" => {
            // candle-like: drop file buffer after decode
            let m = {
                let buf = std::fs::read(path).unwrap();
                plain::ModelProto::decode(buf.as_slice()).unwrap()
            };
            let g = m.graph.as_ref().unwrap();
            let raw: usize = g.initializer.iter().map(|t| t.raw_data.len()).sum();
            println!("initializers {} raw_data {} nodes {}", g.initializer.len(), raw, g.node.len());
        }
        "prost_bytes" => {
            let buf = bytes::Bytes::from(std::fs::read(path).unwrap());
            let m = byt::ModelProto::decode(buf.clone()).unwrap();
            let g = m.graph.as_ref().unwrap();
            let raw: usize = g.initializer.iter().map(|t| t.raw_data.len()).sum();
            let shared = g.initializer.iter().filter(|t| !t.raw_data.is_empty()).all(|t| {
                let p = t.raw_data.as_ptr() as usize;
                let s = buf.as_ptr() as usize;
                p >= s && p < s + buf.len()
            });
            println!(
                "initializers {} raw_data {} nodes {} raw_data_borrows_file_buffer {}",
                g.initializer.len(),
                raw,
                g.node.len(),
                shared
            );
        }
        _ => panic!("mode"),
    }
    eprintln!("inner {:?}", t.elapsed());
}
