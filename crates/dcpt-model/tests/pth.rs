//! PyTorch zip checkpoints as `torch.save` writes them (made here without Python: the pickle's opcodes and the
//! archive's layout are written by hand): where the state dict sits, tensors saved as views in any strides,
//! and entries that cannot be read.

use std::io::Write;
use std::path::{Path, PathBuf};

use dcpt_model::checkpoint::{convert_to_safetensors, read_stored, read_tensors};

/// One tensor entry: its storage (key, storage class, values as little-endian bytes, count) and its view.
struct Entry {
    name: &'static str,
    storage: &'static str,
    class: &'static str,
    bytes: Vec<u8>,
    numel: u32,
    offset: u32,
    size: Vec<u32>,
    stride: Vec<u32>,
}

fn f32_storage(values: impl IntoIterator<Item = f32>) -> (Vec<u8>, u32) {
    let values: Vec<f32> = values.into_iter().collect();
    (
        values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        values.len() as u32,
    )
}

fn contiguous(name: &'static str, storage: &'static str, values: &[f32], size: &[u32]) -> Entry {
    let (bytes, numel) = f32_storage(values.iter().copied());
    let mut stride = vec![1u32; size.len()];
    for i in (0..size.len().saturating_sub(1)).rev() {
        stride[i] = stride[i + 1] * size[i + 1];
    }
    Entry {
        name,
        storage,
        class: "FloatStorage",
        bytes,
        numel,
        offset: 0,
        size: size.to_vec(),
        stride,
    }
}

struct Pickle(Vec<u8>);

impl Pickle {
    fn text(&mut self, s: &str) {
        self.0.push(b'X');
        self.0.extend((s.len() as u32).to_le_bytes());
        self.0.extend(s.as_bytes());
    }
    fn int(&mut self, v: u32) {
        self.0.push(b'J');
        self.0.extend(v.to_le_bytes());
    }
    fn global(&mut self, module: &str, name: &str) {
        self.0.push(b'c');
        self.0.extend(format!("{module}\n{name}\n").as_bytes());
    }
    fn ints(&mut self, values: &[u32]) {
        self.0.push(b'(');
        for &v in values {
            self.int(v);
        }
        self.0.push(b't');
    }
    /// `torch._utils._rebuild_tensor_v2(storage, offset, size, stride, False, OrderedDict())`.
    fn tensor(&mut self, e: &Entry) {
        self.global("torch._utils", "_rebuild_tensor_v2");
        self.0.push(b'(');
        self.0.push(b'(');
        self.text("storage");
        self.global("torch", e.class);
        self.text(e.storage);
        self.text("cpu");
        self.int(e.numel);
        self.0.push(b't');
        self.0.push(b'Q');
        self.int(e.offset);
        self.ints(&e.size);
        self.ints(&e.stride);
        self.0.push(0x89);
        self.global("collections", "OrderedDict");
        self.0.push(b')');
        self.0.push(b'R');
        self.0.push(b't');
        self.0.push(b'R');
    }
    fn state_dict(&mut self, entries: &[Entry]) {
        self.0.push(b'}');
        self.0.push(b'(');
        for e in entries {
            self.text(e.name);
            self.tensor(e);
        }
        self.0.push(b'u');
    }
}

/// Writes `torch.save(obj)` where obj is the state dict under `key` (beside an `epoch` entry), or the state
/// dict itself for `None`.
fn write_pth(path: &Path, key: Option<&str>, entries: &[Entry]) {
    let mut p = Pickle(vec![0x80, 2]);
    match key {
        Some(key) => {
            p.0.push(b'}');
            p.0.push(b'(');
            p.text("epoch");
            p.int(3);
            p.text(key);
            p.state_dict(entries);
            p.0.push(b'u');
        }
        None => p.state_dict(entries),
    }
    p.0.push(b'.');
    let mut zip = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    let stored =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    let mut add = |name: String, bytes: &[u8]| {
        zip.start_file(name, stored).unwrap();
        zip.write_all(bytes).unwrap();
    };
    add("archive/data.pkl".into(), &p.0);
    add("archive/byteorder".into(), b"little");
    let mut written = std::collections::HashSet::new();
    for e in entries {
        if written.insert(e.storage) {
            add(format!("archive/data/{}", e.storage), &e.bytes);
        }
    }
    add("archive/version".into(), b"3\n");
    zip.finish().unwrap();
}

fn values(path: &Path, name: &str) -> Vec<f32> {
    read_tensors(path).unwrap()[name]
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
}

fn temp(name: &str) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(name);
    (dir, path)
}

#[test]
fn the_state_dict_is_found_where_training_scripts_put_it() {
    for key in [Some("net"), Some("model"), Some("state_dict"), None] {
        let (_dir, path) = temp("ck.pth");
        let entries = [
            contiguous("a.weight", "0", &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], &[2, 3]),
            contiguous("a.bias", "1", &[-1.0, 0.5], &[2]),
        ];
        write_pth(&path, key, &entries);
        let stored = read_stored(&path).unwrap();
        assert_eq!(
            stored.tensors.keys().collect::<Vec<_>>(),
            ["a.bias", "a.weight"],
            "{key:?}"
        );
        assert!(stored.unreadable.is_empty());
        assert_eq!(stored.tensors["a.weight"].dims(), [2, 3]);
        assert_eq!(values(&path, "a.weight"), [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        assert_eq!(values(&path, "a.bias"), [-1.0, 0.5]);
    }
}

#[test]
fn views_in_any_strides_read_as_pytorch_reads_them() {
    let (_dir, path) = temp("views.pth.tar");
    // One storage of 0..24 viewed five ways, as `t()`, slicing, `expand` and `narrow` leave tensors.
    let (bytes, numel) = f32_storage((0..24).map(|v| v as f32));
    let view = |name, offset, size: &[u32], stride: &[u32]| Entry {
        name,
        storage: "0",
        class: "FloatStorage",
        bytes: bytes.clone(),
        numel,
        offset,
        size: size.to_vec(),
        stride: stride.to_vec(),
    };
    let entries = [
        view("whole", 0, &[4, 6], &[6, 1]),
        view("transposed", 0, &[6, 4], &[1, 6]),
        view("every_other", 1, &[3, 4], &[8, 2]),
        view("expanded", 6, &[3, 2], &[0, 1]),
        view("narrowed", 18, &[2, 3], &[3, 1]),
    ];
    write_pth(&path, Some("net"), &entries);
    let whole: Vec<f32> = (0..24).map(|v| v as f32).collect();
    assert_eq!(values(&path, "whole"), whole);
    let transposed: Vec<f32> = (0..6)
        .flat_map(|i| (0..4).map(move |j| (j * 6 + i) as f32))
        .collect();
    assert_eq!(values(&path, "transposed"), transposed);
    let every_other: Vec<f32> = (0..3)
        .flat_map(|i| (0..4).map(move |j| (1 + 8 * i + 2 * j) as f32))
        .collect();
    assert_eq!(values(&path, "every_other"), every_other);
    assert_eq!(values(&path, "expanded"), [6.0, 7.0, 6.0, 7.0, 6.0, 7.0]);
    assert_eq!(
        values(&path, "narrowed"),
        [18.0, 19.0, 20.0, 21.0, 22.0, 23.0]
    );
    assert_eq!(read_tensors(&path).unwrap()["transposed"].dims(), [6, 4]);
}

#[test]
fn a_view_past_its_storage_is_refused_naming_the_tensor() {
    let (_dir, path) = temp("bad.pth");
    let mut e = contiguous("w", "0", &[1.0, 2.0, 3.0, 4.0], &[2, 2]);
    e.stride = vec![3, 1];
    write_pth(&path, None, &[e]);
    let msg = read_tensors(&path).unwrap_err().to_string();
    assert!(
        msg.contains("bad.pth") && msg.contains("`w`") && msg.contains("reaches past its storage"),
        "{msg}"
    );
}

#[test]
fn entries_that_cannot_be_read_are_named_and_left_out_of_a_conversion() {
    let (dir, path) = temp("extra.pth.tar");
    let mut mask = contiguous("module.mask", "1", &[0.0], &[1]);
    mask.class = "BoolStorage";
    mask.bytes = vec![1, 0, 1, 1];
    mask.numel = 4;
    mask.size = vec![4];
    let mut count = contiguous("module.count", "2", &[0.0], &[1]);
    count.class = "IntStorage";
    let entries = [contiguous("module.w", "0", &[1.0, 2.0], &[2]), mask, count];
    write_pth(&path, Some("net"), &entries);
    let stored = read_stored(&path).unwrap();
    assert_eq!(stored.tensors.len(), 1);
    let mut names: Vec<(&str, &str)> = stored
        .unreadable
        .iter()
        .map(|(n, why)| (n.as_str(), why.as_str()))
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            ("module.count", "unsupported storage type IntStorage"),
            ("module.mask", "unsupported storage type BoolStorage")
        ]
    );

    // The conversion writes what it read, under the names the loaders read (no DataParallel prefix), and says
    // what it left out.
    let out = dir.path().join("out.safetensors");
    let conversion = convert_to_safetensors(&path, &out).unwrap();
    assert_eq!(conversion.written, 1);
    let mut left: Vec<&str> = conversion
        .left_out
        .iter()
        .map(|(n, _)| n.as_str())
        .collect();
    left.sort();
    assert_eq!(left, ["count", "mask"]);
    let back = read_tensors(&out).unwrap();
    assert_eq!(back.keys().collect::<Vec<_>>(), ["w"]);
    assert_eq!(back["w"].to_vec1::<f32>().unwrap(), [1.0, 2.0]);
}

#[test]
fn an_archive_without_a_pickle_is_refused() {
    let (_dir, path) = temp("empty.pth");
    let mut zip = zip::ZipWriter::new(std::fs::File::create(&path).unwrap());
    zip.start_file("archive/version", zip::write::SimpleFileOptions::default())
        .unwrap();
    zip.write_all(b"3\n").unwrap();
    zip.finish().unwrap();
    let msg = read_tensors(&path).unwrap_err().to_string();
    assert!(
        msg.contains("empty.pth") && msg.contains("without the data.pkl"),
        "{msg}"
    );
}
