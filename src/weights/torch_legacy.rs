//! Reader for the legacy (pre-1.6, non-zip) torch pickle format.
//!
//! `torch.save` used to write five pickles back to back (magic number, protocol version, system
//! info, the object itself, the list of storage keys) followed by every storage's raw bytes, each
//! behind an 8-byte little-endian element count. `candle_core::pickle::read_all` only reads the
//! zip format, so this file parses the pickles with candle's `Stack` and slices the storages
//! itself.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{Context, bail, ensure};
use candle_core::pickle::{Object, Stack, TensorInfo};
use candle_core::{DType, Device, Tensor};

/// The `LONG1` pickle torch writes first: proto 2, 10-byte integer 0x1950a86a20f9469cfc6c, stop.
/// Checked byte for byte because candle's `Stack` overflows an i64 on a 10-byte integer.
const MAGIC_PICKLE: [u8; 15] =
    [0x80, 0x02, 0x8a, 0x0a, 0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19, 0x2e];
const PROTOCOL_VERSION: i32 = 1001;

/// Reads every floating-point tensor of a legacy torch `state_dict` file as contiguous f32 on
/// the CPU, in file order. Integer tensors (BatchNorm's `num_batches_tracked` step counters) are
/// training bookkeeping and are left out.
pub fn read_state_dict(path: &Path) -> anyhow::Result<Vec<(String, Tensor)>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    parse_state_dict(&bytes).with_context(|| format!("{} is not a readable legacy torch file", path.display()))
}

fn parse_state_dict(bytes: &[u8]) -> anyhow::Result<Vec<(String, Tensor)>> {
    ensure!(bytes.starts_with(&MAGIC_PICKLE), "no legacy torch magic number (a zip-format file, or not torch at all)");
    let mut rest = &bytes[MAGIC_PICKLE.len()..];

    match read_pickle(&mut rest).context("protocol version")? {
        Object::Int(PROTOCOL_VERSION) => {}
        other => bail!("unsupported protocol version {other:?}, expected {PROTOCOL_VERSION}"),
    }
    let sys_info = read_pickle(&mut rest).context("system info")?;
    ensure!(is_little_endian(sys_info), "the file was written on a big-endian machine");

    let Object::Dict(entries) = read_pickle(&mut rest).context("state dict")? else {
        bail!("the saved object is not a state dict");
    };
    let mut infos = Vec::with_capacity(entries.len());
    for (name, value) in entries {
        let label = format!("{name:?}");
        // `into_tensor_info` joins a directory and the storage key; an empty directory leaves "/key".
        if let Some(info) = value.into_tensor_info(name, Path::new("")).with_context(|| format!("tensor {label}"))? {
            infos.push(info);
        }
    }

    let Object::List(keys) = read_pickle(&mut rest).context("storage keys")? else {
        bail!("the storage key list is not a list");
    };
    let storages = split_storages(rest, keys, &infos)?;

    let mut tensors = Vec::with_capacity(infos.len());
    for info in &infos {
        if !matches!(info.dtype, DType::F32 | DType::F64 | DType::F16 | DType::BF16) {
            continue;
        }
        let storage = &storages[storage_key(info)];
        let tensor = gather(info, storage).with_context(|| format!("tensor {}", info.name))?;
        tensors.push((info.name.clone(), tensor));
    }
    Ok(tensors)
}

fn read_pickle(rest: &mut &[u8]) -> anyhow::Result<Object> {
    let mut stack = Stack::empty();
    stack.read_loop(rest)?;
    Ok(stack.finalize()?)
}

fn is_little_endian(sys_info: Object) -> bool {
    let Object::Dict(entries) = sys_info else { return false };
    entries
        .into_iter()
        .any(|(key, value)| key == Object::Unicode("little_endian".into()) && value == Object::Bool(true))
}

fn storage_key(info: &TensorInfo) -> &str {
    info.path.strip_prefix('/').unwrap_or(&info.path)
}

/// A storage's raw little-endian bytes and its element type.
struct Storage<'a> {
    dtype: DType,
    bytes: &'a [u8],
}

impl Storage<'_> {
    fn len(&self) -> usize {
        self.bytes.len() / self.dtype.size_in_bytes()
    }

    fn element(&self, index: usize) -> f32 {
        let size = self.dtype.size_in_bytes();
        let b = &self.bytes[index * size..(index + 1) * size];
        match self.dtype {
            DType::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
            DType::F64 => f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f32,
            DType::F16 => half::f16::from_le_bytes([b[0], b[1]]).to_f32(),
            DType::BF16 => half::bf16::from_le_bytes([b[0], b[1]]).to_f32(),
            other => unreachable!("integer storage {other:?} is never read as f32"),
        }
    }
}

/// Cuts the data section into one slice per storage key, in the order the key list gives.
fn split_storages<'a>(
    mut rest: &'a [u8],
    keys: Vec<Object>,
    infos: &[TensorInfo],
) -> anyhow::Result<HashMap<String, Storage<'a>>> {
    let dtypes: HashMap<&str, DType> = infos.iter().map(|info| (storage_key(info), info.dtype)).collect();
    let mut storages = HashMap::with_capacity(keys.len());
    for key in keys {
        let Object::Unicode(key) = key else { bail!("storage key {key:?} is not a string") };
        let &dtype = dtypes.get(key.as_str()).with_context(|| format!("storage {key} belongs to no tensor"))?;
        ensure!(rest.len() >= 8, "truncated before the size of storage {key}");
        let (count, tail) = rest.split_at(8);
        let count = u64::from_le_bytes(count.try_into().expect("split at 8"));
        let len = usize::try_from(count)
            .ok()
            .and_then(|c| c.checked_mul(dtype.size_in_bytes()))
            .filter(|&len| len <= tail.len())
            .with_context(|| format!("truncated inside storage {key} ({count} elements)"))?;
        let (bytes, tail) = tail.split_at(len);
        storages.insert(key, Storage { dtype, bytes });
        rest = tail;
    }
    ensure!(rest.is_empty(), "{} unexpected bytes after the last storage", rest.len());
    for info in infos {
        ensure!(storages.contains_key(storage_key(info)), "tensor {} has no storage in the key list", info.name);
    }
    Ok(storages)
}

/// Copies a (possibly offset and strided) view out of its storage into a contiguous f32 tensor.
fn gather(info: &TensorInfo, storage: &Storage) -> anyhow::Result<Tensor> {
    let dims = info.layout.dims();
    let strides = info.layout.stride();
    // candle's pickle reader records the storage offset in bytes.
    let start = info.layout.start_offset() / info.dtype.size_in_bytes();
    let numel = dims.iter().try_fold(1usize, |n, &d| n.checked_mul(d)).context("the element count overflows")?;
    if numel > 0 {
        let last = dims.iter().zip(strides).try_fold(start, |end, (&d, &s)| end.checked_add((d - 1).checked_mul(s)?));
        let fits = last.is_some_and(|last| last < storage.len());
        ensure!(fits, "the view reaches past its {}-element storage", storage.len());
    }
    let mut values = Vec::with_capacity(numel);
    let mut index = vec![0usize; dims.len()];
    let mut offset = start;
    for _ in 0..numel {
        values.push(storage.element(offset));
        // Odometer increment over the dims, last dim fastest.
        for axis in (0..dims.len()).rev() {
            index[axis] += 1;
            offset += strides[axis];
            if index[axis] < dims[axis] {
                break;
            }
            offset -= strides[axis] * dims[axis];
            index[axis] = 0;
        }
    }
    Ok(Tensor::from_vec(values, dims, &Device::Cpu)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Just enough of a pickle writer to produce legacy torch files.
    #[derive(Default)]
    struct Pickle(Vec<u8>);

    impl Pickle {
        fn op(&mut self, op: u8) -> &mut Self {
            self.0.push(op);
            self
        }
        fn global(&mut self, module: &str, name: &str) -> &mut Self {
            self.0.push(b'c');
            self.0.extend(format!("{module}\n{name}\n").as_bytes());
            self
        }
        fn str(&mut self, s: &str) -> &mut Self {
            self.0.push(b'X');
            self.0.extend((s.len() as u32).to_le_bytes());
            self.0.extend(s.as_bytes());
            self
        }
        fn int(&mut self, v: i32) -> &mut Self {
            self.0.push(b'J');
            self.0.extend(v.to_le_bytes());
            self
        }
        fn ints(&mut self, values: &[i32]) -> &mut Self {
            self.op(b'(');
            values.iter().for_each(|&v| {
                self.int(v);
            });
            self.op(b't')
        }
        /// `_rebuild_tensor_v2(storage, offset, size, stride, False, OrderedDict())`.
        fn tensor(&mut self, class: &str, key: &str, numel: i32, offset: i32, size: &[i32], stride: &[i32]) {
            self.global("torch._utils", "_rebuild_tensor_v2").op(b'(');
            self.op(b'(').str("storage").global("torch", class).str(key).str("cpu").int(numel).op(b'N');
            self.op(b't').op(b'Q').int(offset).ints(size).ints(stride).op(0x89);
            self.global("collections", "OrderedDict").op(b')').op(b'R').op(b't').op(b'R');
        }
    }

    /// A file holding a contiguous [2,3] tensor, its transpose as an offset strided view of a
    /// second storage, and an int64 step counter.
    fn sample_file() -> Vec<u8> {
        let mut file = MAGIC_PICKLE.to_vec();
        let mut p = Pickle::default();
        p.op(0x80).op(2).int(PROTOCOL_VERSION).op(b'.');
        p.op(0x80).op(2).op(b'}').str("little_endian").op(0x88).op(b's').op(b'.');
        p.op(0x80).op(2).global("collections", "OrderedDict").op(b')').op(b'R');
        p.str("plain");
        p.tensor("FloatStorage", "10", 6, 0, &[2, 3], &[3, 1]);
        p.op(b's').str("strided");
        p.tensor("FloatStorage", "11", 7, 1, &[3, 2], &[1, 3]);
        p.op(b's').str("bn.num_batches_tracked");
        p.tensor("LongStorage", "12", 1, 0, &[], &[]);
        p.op(b's').op(b'.');
        p.op(0x80).op(2).op(b']').str("10").op(b'a').str("11").op(b'a').str("12").op(b'a').op(b'.');
        file.extend(p.0);
        let storage = |values: &[f32]| {
            let mut bytes = (values.len() as u64).to_le_bytes().to_vec();
            values.iter().for_each(|v| bytes.extend(v.to_le_bytes()));
            bytes
        };
        file.extend(storage(&[0., 1., 2., 3., 4., 5.]));
        file.extend(storage(&[-1., 0., 1., 2., 3., 4., 5.]));
        file.extend(1u64.to_le_bytes());
        file.extend(7i64.to_le_bytes());
        file
    }

    #[test]
    fn reads_contiguous_and_strided_views_and_skips_integer_tensors() {
        let tensors = parse_state_dict(&sample_file()).unwrap();
        let names: Vec<_> = tensors.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["plain", "strided"]);
        assert_eq!(tensors[0].1.to_vec2::<f32>().unwrap(), [[0., 1., 2.], [3., 4., 5.]]);
        assert_eq!(tensors[1].1.to_vec2::<f32>().unwrap(), [[0., 3.], [1., 4.], [2., 5.]]);
    }

    #[test]
    fn every_truncation_is_an_error() {
        let file = sample_file();
        for len in 0..file.len() {
            assert!(parse_state_dict(&file[..len]).is_err(), "a file cut at {len} bytes was accepted");
        }
    }

    #[test]
    fn garbage_and_zip_files_are_errors() {
        assert!(parse_state_dict(b"PK\x03\x04 a zip-format checkpoint").is_err());
        let mut file = sample_file();
        file.truncate(MAGIC_PICKLE.len());
        file.extend(b"\xff\xfe not a pickle");
        assert!(parse_state_dict(&file).is_err());
        let mut trailing = sample_file();
        trailing.push(0);
        assert!(parse_state_dict(&trailing).is_err());
    }

    #[test]
    fn a_missing_file_names_its_path() {
        let err = read_state_dict(Path::new("/nonexistent/model.pth")).unwrap_err();
        assert!(format!("{err:#}").contains("/nonexistent/model.pth"));
    }
}
