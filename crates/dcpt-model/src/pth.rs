//! PyTorch zip checkpoints (`torch.save` since PyTorch 1.6), read without Python.
//!
//! candle's unpickler (`candle_core::pickle`) turns the archive's `data.pkl` into objects and each tensor entry
//! into its storage, dtype and layout. This module takes the state dict from where training scripts put it
//! ([`STATE_DICT_KEYS`]), reads each storage from the archive once and builds every tensor in whatever strides
//! it was saved with (a transposed or sliced view, an expanded one: candle's own reader takes only contiguous
//! tensors), and names each entry it cannot build (a storage of bool, int32, complex … values) with the reason,
//! where candle's reader leaves such entries out with a bare line on stderr.

use std::collections::BTreeMap;
use std::io::{BufReader, Read};
use std::path::Path;

use candle_core::pickle::{Object, Stack, TensorInfo};
use candle_core::{Device, Tensor};

use crate::error::{ModelError, Result};

/// Where a `.pth` file's state dict may sit, in the order looked at: `net` (the authors' pytracking trainer),
/// `model` (the MAE release and timm-style training scripts), `state_dict` (PyTorch Lightning); else it is the
/// top-level dict itself.
pub const STATE_DICT_KEYS: [&str; 3] = ["net", "model", "state_dict"];

/// The state dict of a PyTorch checkpoint.
#[derive(Debug)]
pub struct PthContents {
    /// Every tensor, by name, in the dtype it was stored in.
    pub tensors: BTreeMap<String, Tensor>,
    /// Tensor entries that could not be built, `(name, why)`: storages of types candle has no dtype for.
    pub unreadable: Vec<(String, String)>,
    /// The entry of [`STATE_DICT_KEYS`] the state dict was under, `None` for the top level.
    pub key: Option<&'static str>,
}

/// Reads the state dict of the PyTorch zip checkpoint at `path` ([`STATE_DICT_KEYS`] says where it is looked
/// for). Errors name the file.
pub fn read_pth(path: &Path) -> Result<PthContents> {
    let bad = |message: String| ModelError::NotACheckpoint {
        path: path.into(),
        message,
    };
    let file = std::fs::File::open(path).map_err(|source| ModelError::Io {
        path: path.into(),
        source,
    })?;
    let mut zip = zip::ZipArchive::new(BufReader::new(file))
        .map_err(|e| bad(format!("not a readable zip archive ({e})")))?;
    let names: Vec<String> = zip
        .file_names()
        .map(|n| n.map(|n| n.into_owned()))
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| {
            bad(format!(
                "an entry name of the zip archive cannot be read ({e})"
            ))
        })?;
    let pickles: Vec<&String> = names.iter().filter(|n| n.ends_with("data.pkl")).collect();
    let pickle = match pickles.as_slice() {
        [one] => (*one).clone(),
        [] => {
            return Err(bad(
                "a zip archive without the data.pkl of a torch.save".into()
            ))
        }
        more => {
            return Err(bad(format!(
                "a zip archive with {} data.pkl files (one torch.save has one)",
                more.len()
            )))
        }
    };
    let prefix = pickle.strip_suffix("data.pkl").unwrap_or_default();
    if let Ok(mut entry) = zip.by_name(&format!("{prefix}byteorder")) {
        let mut order = String::new();
        // An unreadable marker is taken as little-endian, what every file without one is.
        if entry.read_to_string(&mut order).is_ok() && order.trim() == "big" {
            return Err(bad(
                "saved on a big-endian machine; re-save it with torch.save on a little-endian one"
                    .into(),
            ));
        }
    }
    let object = {
        let entry = zip
            .by_name(&pickle)
            .map_err(|e| bad(format!("{pickle}: {e}")))?;
        let mut stack = Stack::empty();
        stack
            .read_loop(&mut BufReader::new(entry))
            .map_err(|e| bad(format!("{pickle}: {}", without_backtrace(e))))?;
        stack
            .finalize()
            .map_err(|e| bad(format!("{pickle}: {}", without_backtrace(e))))?
    };
    // Tensors name their storage as `<pickle without .pkl>/<key>`.
    let storage_dir = pickle.strip_suffix(".pkl").unwrap_or(&pickle).to_string();
    let (key, infos, unreadable) = state_dict(object, Path::new(&storage_dir));

    // Each storage is read once, however many tensors view it, and dropped after its last one.
    let mut by_storage: BTreeMap<String, Vec<TensorInfo>> = BTreeMap::new();
    for info in infos {
        by_storage.entry(info.path.clone()).or_default().push(info);
    }
    let mut tensors = BTreeMap::new();
    for (storage_path, views) in by_storage {
        let mut bytes = Vec::new();
        zip.by_name(&storage_path)
            .and_then(|mut e| e.read_to_end(&mut bytes).map_err(Into::into))
            .map_err(|e| bad(format!("storage {storage_path}: {e}")))?;
        for info in views {
            let t = tensor_from_storage(&info, &bytes).map_err(|message| {
                bad(format!(
                    "tensor `{}` (storage {storage_path}): {message}",
                    info.name
                ))
            })?;
            tensors.insert(info.name, t);
        }
    }
    Ok(PthContents {
        tensors,
        unreadable,
        key,
    })
}

type Entries = Vec<(Object, Object)>;

/// The tensor entries of the state dict in `object`, the first of [`STATE_DICT_KEYS`] that holds any, else the
/// top level's.
fn state_dict(
    object: Object,
    storage_dir: &Path,
) -> (Option<&'static str>, Vec<TensorInfo>, Vec<(String, String)>) {
    // A TorchScript archive holds its module's attributes as the arguments of a BUILD.
    let object = match object {
        Object::Build { callable, args } => match *callable {
            Object::Reduce { callable, .. }
                if matches!(&*callable, Object::Class { module_name, class_name }
                    if module_name == "__torch__" && class_name == "Module") =>
            {
                *args
            }
            callable => Object::Build {
                callable: Box::new(callable),
                args,
            },
        },
        object => object,
    };
    let Object::Dict(mut top) = object else {
        return (None, Vec::new(), Vec::new());
    };
    for key in STATE_DICT_KEYS {
        let at = top.iter().position(|(k, v)| {
            matches!(k, Object::Unicode(s) if s == key) && matches!(v, Object::Dict(_))
        });
        if let Some(at) = at {
            let (_, Object::Dict(entries)) = top.swap_remove(at) else {
                unreachable!("matched as a dict above")
            };
            let (infos, unreadable) = tensor_entries(entries, storage_dir);
            if !infos.is_empty() || !unreadable.is_empty() {
                return (Some(key), infos, unreadable);
            }
        }
    }
    let (infos, unreadable) = tensor_entries(top, storage_dir);
    (None, infos, unreadable)
}

/// The tensors among a dict's entries; entries that are no tensor (numbers, strings, nested objects) are passed
/// over, tensors that cannot be described are returned with the reason.
fn tensor_entries(
    entries: Entries,
    storage_dir: &Path,
) -> (Vec<TensorInfo>, Vec<(String, String)>) {
    let mut infos = Vec::new();
    let mut unreadable = Vec::new();
    for (name, value) in entries {
        let Object::Unicode(name) = name else {
            continue;
        };
        match value.into_tensor_info(Object::Unicode(name.clone()), storage_dir) {
            Ok(Some(info)) => infos.push(info),
            Ok(None) => {}
            Err(e) => unreadable.push((name, without_backtrace(e))),
        }
    }
    (infos, unreadable)
}

/// The tensor `info` describes, built from its storage's `bytes` (little-endian values) in any strides.
fn tensor_from_storage(info: &TensorInfo, bytes: &[u8]) -> std::result::Result<Tensor, String> {
    let layout = &info.layout;
    let elem = info.dtype.size_in_bytes();
    let stored = bytes.len() / elem;
    if stored < info.storage_size {
        return Err(format!(
            "the storage holds {stored} values, {} were saved",
            info.storage_size
        ));
    }
    // candle's layout holds the storage offset in bytes.
    let start = layout.start_offset() / elem;
    let dims = layout.dims();
    let count: usize = dims.iter().product();
    let past_end = || {
        format!(
            "its view (shape {dims:?}, strides {:?}, offset {start}) reaches past its storage of {stored} values",
            layout.stride()
        )
    };
    let data: std::borrow::Cow<[u8]> = if count == 0 {
        std::borrow::Cow::Borrowed(&[])
    } else if layout.is_contiguous() {
        let end = start
            .checked_add(count)
            .filter(|&e| e <= stored)
            .ok_or_else(past_end)?;
        std::borrow::Cow::Borrowed(&bytes[start * elem..end * elem])
    } else {
        // The farthest value the view reaches decides whether it stays inside the storage.
        dims.iter()
            .zip(layout.stride())
            .try_fold(start, |at, (&d, &s)| {
                at.checked_add((d - 1).checked_mul(s)?)
            })
            .filter(|&last| last < stored)
            .ok_or_else(past_end)?;
        let mut out = Vec::with_capacity(count * elem);
        let mut index = vec![0usize; dims.len()];
        for _ in 0..count {
            let at = start
                + index
                    .iter()
                    .zip(layout.stride())
                    .map(|(i, s)| i * s)
                    .sum::<usize>();
            out.extend_from_slice(&bytes[at * elem..(at + 1) * elem]);
            // Row-major order: the last index runs fastest.
            for axis in (0..dims.len()).rev() {
                index[axis] += 1;
                if index[axis] < dims[axis] {
                    break;
                }
                index[axis] = 0;
            }
        }
        std::borrow::Cow::Owned(out)
    };
    Tensor::from_raw_buffer(&data, info.dtype, dims, &Device::Cpu).map_err(without_backtrace)
}

/// candle's message alone: with `RUST_BACKTRACE` set its errors also carry a backtrace, which is no reason.
fn without_backtrace(e: candle_core::Error) -> String {
    match e {
        candle_core::Error::WithBacktrace { inner, .. } => inner.to_string(),
        e => e.to_string(),
    }
}
