//! Checkpoints: named groups of tensors in one `.safetensors` file with a
//! metadata header.
//!
//! # File layout
//!
//! A checkpoint is a standard [safetensors] file, readable by any safetensors
//! implementation (e.g. Python's `safetensors.numpy.load_file`). Tensors are
//! keyed by dotted names, and a *group* is everything under one first-level
//! prefix:
//!
//! ```text
//! policy.linear1.weight               [out, in]   F32   (PyTorch nn.Linear layout)
//! policy.linear1.bias                 [out]       F32
//! critic.linear4.bias                 [out]       F32
//! optim.policy.linear1.weight.exp_avg [out, in]   F32
//! ```
//!
//! Tensors are stored with exactly the dtype, shape and bits they were given
//! (row-major, little-endian); nothing is converted. Supported dtypes are
//! `F32`, `F64`, `I64`, `I32`, `I16`, `U32` and `U8`.
//!
//! The framing is the [safetensors] crate's (`serialize` with the metadata
//! map, `SafeTensors::read_metadata` / `deserialize`, its header validation)
//! and the tensor bytes candle's (`safetensors::View for Tensor`,
//! [`candle_core::safetensors::Load`]); this module adds the nlbac metadata
//! and the checks below. Only the header-only reader ([`read_metadata_only`])
//! reads the 8-byte length prefix itself, as the crate reads a header only
//! out of the whole file.
//!
//! The safetensors `__metadata__` map (string -> string) holds:
//!
//! | key              | value                                                    |
//! |------------------|----------------------------------------------------------|
//! | `format`         | `"nlbac-checkpoint"`                                     |
//! | `format_version` | [`FORMAT_VERSION`] in decimal (`"1"`)                    |
//! | `crate_version`  | the `nlbac` version that wrote the file                  |
//! | `algo`, `env`    | which algorithm / environment the run used               |
//! | `seed`, `episode`, `step` | decimal `u64`                                   |
//! | `config`         | the full run configuration, as a JSON document           |
//! | `state`          | the run's training state (counters, Lagrange multipliers, RNG state, ...) as a JSON document: each algorithm's typed state struct ([`CheckpointMeta::set_state`], [`Checkpoint::state`]) |
//! | `numerics`       | the writer's CPU, kernel families and threads ([`Numerics`]) as JSON; optional on load (files written before it have none) |
//!
//! # Guarantees
//!
//! - [`save`] is atomic: the file is written to a sibling temporary file
//!   (`.<name>.tmp-<pid>-<n>`, [`crate::util::write_atomic`]), fsynced, and
//!   renamed over `path`, so a reader
//!   (or a crash) sees either the old checkpoint or the new one, never a mix.
//! - [`save`] refuses tensors containing NaN or infinity, so a diverged run
//!   never replaces a good checkpoint with a bad one.
//! - Floating-point numbers in `config` and `state` round-trip **bit for
//!   bit**: they are written in shortest round-trip form and read back with
//!   `serde_json`'s correctly rounded `float_roundtrip` parser (its default
//!   parser may be off by one ulp, which would make a resumed run diverge).
//! - [`load`] never panics on bad input: a missing, empty, truncated or
//!   corrupt file, a plain safetensors file, or a checkpoint of another format
//!   version all give an error naming the path and the problem.
//!
//! [safetensors]: https://github.com/huggingface/safetensors

use std::collections::{BTreeMap, HashMap, HashSet};
use std::fs;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use candle_core::safetensors::Load;
use candle_core::{DType, Device, Tensor};
use safetensors::tensor::Metadata;
use safetensors::{SafeTensorError, SafeTensors};
use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::error::{NlbacError, Result};
use crate::provenance::Numerics;

/// Value of the `format` metadata key of every nlbac checkpoint.
pub const FORMAT: &str = "nlbac-checkpoint";

/// Version of the checkpoint layout this build writes and reads.
pub const FORMAT_VERSION: u32 = 1;

/// Metadata keys written by [`save`] and required by [`load`].
const KEY_FORMAT: &str = "format";
const KEY_FORMAT_VERSION: &str = "format_version";
const KEY_CRATE_VERSION: &str = "crate_version";
const KEY_ALGO: &str = "algo";
const KEY_ENV: &str = "env";
const KEY_SEED: &str = "seed";
const KEY_EPISODE: &str = "episode";
const KEY_STEP: &str = "step";
const KEY_CONFIG: &str = "config";
const KEY_STATE: &str = "state";
const KEY_NUMERICS: &str = "numerics";

/// Size of the little-endian `u64` header-length prefix that opens every
/// safetensors file (read by hand only by the header-only reader).
const PREFIX_LEN: u64 = 8;

/// Descriptive metadata stored in a checkpoint's header.
#[derive(Clone, Debug, PartialEq)]
pub struct CheckpointMeta {
    /// Algorithm name, e.g. `"nlbac"` or `"sac"`; checked by [`Checkpoint::expect_kind`].
    pub algo: String,
    /// Environment name, e.g. `"car_following"`; checked by [`Checkpoint::expect_kind`].
    pub env: String,
    /// Seed of the run.
    pub seed: u64,
    /// Number of completed episodes when the checkpoint was written.
    pub episode: u64,
    /// Number of completed environment steps when the checkpoint was written.
    pub step: u64,
    /// The full run configuration.
    pub config: serde_json::Value,
    /// The run's training state (counters, multipliers, RNG state...),
    /// written by [`Self::set_state`] and read by [`Checkpoint::state`].
    /// Floats round-trip bit for bit.
    pub state: serde_json::Value,
    /// The numerics of the process that wrote the file: [`save`] always
    /// records its own ([`Numerics::current`]), whatever this field holds;
    /// [`load`] fills it (`None` for files from before the key existed).
    pub numerics: Option<Numerics>,
}

impl CheckpointMeta {
    /// Metadata for episode 0, step 0, with `null` config and state.
    pub fn new(algo: impl Into<String>, env: impl Into<String>, seed: u64) -> Self {
        CheckpointMeta {
            algo: algo.into(),
            env: env.into(),
            seed,
            episode: 0,
            step: 0,
            config: serde_json::Value::Null,
            state: serde_json::Value::Null,
            numerics: None,
        }
    }

    /// Metadata of a training run at `episode` / `step` with its `config`.
    pub fn for_run(algo: &str, env: &str, seed: u64, episode: u64, step: u64, config: &impl serde::Serialize) -> Result<Self> {
        let mut meta = Self::new(algo, env, seed);
        meta.episode = episode;
        meta.step = step;
        meta.config = serde_json::to_value(config).map_err(|e| NlbacError::json("config", e))?;
        Ok(meta)
    }

    /// Set [`Self::state`] to the typed run state `state` (read back by
    /// [`Checkpoint::state`]).
    pub fn set_state(&mut self, state: &impl Serialize) -> Result<()> {
        self.state = serde_json::to_value(state).map_err(|e| NlbacError::json("checkpoint state", e))?;
        Ok(())
    }
}

/// Check that the side file `side` (e.g. a replay memory) was written at the
/// same episode and step as the checkpoint `ck`: a save interrupted between
/// the two files leaves them out of step, and resuming would mix states.
pub fn check_side_file(side: &Path, ck: &CheckpointMeta) -> Result<()> {
    let meta = read_metadata_only(side)?;
    if (meta.episode, meta.step) != (ck.episode, ck.step) {
        return Err(NlbacError::checkpoint(
            side,
            format!(
                "was written at episode {} step {}, the checkpoint at episode {} step {} (a save was interrupted); restart the run with --force",
                meta.episode, meta.step, ck.episode, ck.step
            ),
        ));
    }
    Ok(())
}

/// A loaded checkpoint: its metadata and its tensors, keyed by dotted name.
#[derive(Clone, Debug)]
pub struct Checkpoint {
    /// The file it was loaded from (used in error messages).
    pub path: PathBuf,
    /// The metadata header.
    pub meta: CheckpointMeta,
    /// Version of the `nlbac` crate that wrote the file.
    pub crate_version: String,
    tensors: BTreeMap<String, Tensor>,
}

// ---------------------------------------------------------------------------
// Saving
// ---------------------------------------------------------------------------

/// Write `tensors` and `meta` to `path` as one safetensors file.
///
/// Tensors are stored with their own dtype, shape and bits (see the module
/// docs for the supported dtypes); they may live on any device.
///
/// The write is atomic ([`crate::util::write_atomic`]: a temporary sibling
/// `.<name>.tmp-<pid>-<n>`, fsynced, renamed over `path`). Nothing is written, and
/// an existing file at `path` is left untouched, when:
/// - a tensor contains NaN or infinity ([`NlbacError::NonFinite`], naming it);
/// - two tensors share a name, or a name is empty, has an empty dotted
///   segment (`a..b`, `.a`, `a.`), contains a control character, or is the
///   reserved `__metadata__`;
/// - a tensor has an unsupported dtype;
/// - the parent directory of `path` does not exist (it is not created).
pub fn save(path: &Path, meta: &CheckpointMeta, tensors: &[(String, Tensor)]) -> Result<()> {
    let parent = parent_dir(path);
    if !parent.is_dir() {
        return Err(NlbacError::checkpoint(path, format!("cannot save: parent directory {} does not exist", parent.display())));
    }
    if path.is_dir() {
        return Err(NlbacError::checkpoint(path, "cannot save: the path is a directory"));
    }
    if path.file_name().is_none() {
        return Err(NlbacError::checkpoint(path, "cannot save: the path does not name a file"));
    }

    let mut seen = HashSet::with_capacity(tensors.len());
    let mut views = Vec::with_capacity(tensors.len());
    for (name, tensor) in tensors {
        validate_name(path, name)?;
        if !seen.insert(name.as_str()) {
            return Err(NlbacError::checkpoint(path, format!("cannot save: duplicate tensor name `{name}`")));
        }
        if !SUPPORTED_DTYPES.contains(&tensor.dtype()) {
            return Err(NlbacError::checkpoint(
                path,
                format!("cannot save tensor `{name}`: dtype {:?} is not supported (use F32, F64, I64, I32, I16, U32 or U8)", tensor.dtype()),
            ));
        }
        // Candle's `safetensors::View for Tensor` copies the bytes out and
        // panics if it cannot, so hand it CPU tensors (a cheap clone for
        // those already there): reading one of those cannot fail.
        let cpu = tensor.to_device(&Device::Cpu).map_err(|e| NlbacError::checkpoint(path, format!("cannot read tensor `{name}`: {e}")))?;
        check_finite_while("write", path, name, &cpu)?;
        views.push((name.as_str(), cpu));
    }

    let bytes = safetensors::serialize(views, Some(build_metadata(path, meta)?))
        .map_err(|e| NlbacError::SafeTensors { path: path.to_path_buf(), message: format!("cannot serialize checkpoint: {e}") })?;

    crate::util::write_atomic(path, &bytes)
}

/// The directory that holds `path` (`.` for a bare file name).
fn parent_dir(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

fn validate_name(path: &Path, name: &str) -> Result<()> {
    let problem = if name.is_empty() {
        Some("is empty")
    } else if name == "__metadata__" {
        Some("is reserved by the safetensors format")
    } else if name.split('.').any(str::is_empty) {
        Some("has an empty dotted segment")
    } else if name.chars().any(char::is_control) {
        Some("contains a control character")
    } else {
        None
    };
    match problem {
        Some(p) => Err(NlbacError::checkpoint(path, format!("cannot save: tensor name {name:?} {p}"))),
        None => Ok(()),
    }
}

/// The metadata map written into the header.
fn build_metadata(path: &Path, meta: &CheckpointMeta) -> Result<HashMap<String, String>> {
    let json = |key: &str, v: &serde_json::Value| {
        serde_json::to_string(v).map_err(|e| NlbacError::checkpoint(path, format!("cannot serialize metadata `{key}`: {e}")))
    };
    let entries = [
        (KEY_FORMAT, FORMAT.to_string()),
        (KEY_FORMAT_VERSION, FORMAT_VERSION.to_string()),
        (KEY_CRATE_VERSION, env!("CARGO_PKG_VERSION").to_string()),
        (KEY_ALGO, meta.algo.clone()),
        (KEY_ENV, meta.env.clone()),
        (KEY_SEED, meta.seed.to_string()),
        (KEY_EPISODE, meta.episode.to_string()),
        (KEY_STEP, meta.step.to_string()),
        (KEY_CONFIG, json(KEY_CONFIG, &meta.config)?),
        (KEY_STATE, json(KEY_STATE, &meta.state)?),
        (KEY_NUMERICS, json(KEY_NUMERICS, &serde_json::json!(Numerics::current()))?),
    ];
    Ok(entries.into_iter().map(|(k, v)| (k.to_string(), v)).collect())
}

/// The dtypes a checkpoint stores (candle has them all; `safetensors`
/// names them alike).
const SUPPORTED_DTYPES: [DType; 7] = [DType::F32, DType::F64, DType::I64, DType::I32, DType::I16, DType::U32, DType::U8];

/// Refuse NaN and infinity in tensor `name`; `doing` says what is refused
/// ("write" or "load") in the message.
fn check_finite_while(doing: &str, path: &Path, name: &str, tensor: &Tensor) -> Result<()> {
    let read_err = |e: candle_core::Error| NlbacError::checkpoint(path, format!("cannot read tensor `{name}`: {e}"));
    let flat = tensor.flatten_all().map_err(read_err)?;
    let (count, first) = match tensor.dtype() {
        DType::F32 => non_finite(flat.to_vec1::<f32>().map_err(read_err)?.into_iter().map(f64::from)),
        DType::F64 => non_finite(flat.to_vec1::<f64>().map_err(read_err)?.into_iter()),
        _ => return Ok(()),
    };
    match first {
        None => Ok(()),
        Some((i, x)) => Err(NlbacError::NonFinite(format!(
            "tensor `{name}` has {count} non-finite value(s) (first at flat index {i}: {x}); \
             refusing to {doing} checkpoint {}",
            path.display()
        ))),
    }
}

/// How many of `values` are NaN or infinite, and the first of them (its
/// index and value).
fn non_finite(values: impl Iterator<Item = f64>) -> (usize, Option<(usize, f64)>) {
    let mut first = None;
    let mut count = 0usize;
    for (i, x) in values.enumerate() {
        if !x.is_finite() {
            count += 1;
            first.get_or_insert((i, x));
        }
    }
    (count, first)
}

// ---------------------------------------------------------------------------
// Loading
// ---------------------------------------------------------------------------

/// Load a checkpoint from `path`, placing its tensors on the CPU.
///
/// See [`load_on`].
pub fn load(path: &Path) -> Result<Checkpoint> {
    load_on(path, &Device::Cpu)
}

/// Load a checkpoint from `path`, placing its tensors on `device`.
///
/// Errors (never panics), each naming `path`:
/// - [`NlbacError::Io`] if the file cannot be read (missing, a directory...);
/// - [`NlbacError::SafeTensors`] if it is not a well-formed safetensors file
///   (empty, truncated, corrupt header, garbage);
/// - [`NlbacError::Checkpoint`] if it is a safetensors file but not an nlbac
///   checkpoint (no metadata, another `format`), has another
///   `format_version` ("format version 7, this build reads 1"), lacks a
///   metadata key, has corrupt `config`/`state` JSON, or holds a tensor of an
///   unsupported dtype;
/// - [`NlbacError::NonFinite`] if a float tensor holds NaN or infinity (a
///   checkpoint this library writes never does: [`save`] refuses them).
pub fn load_on(path: &Path, device: &Device) -> Result<Checkpoint> {
    let bytes = fs::read(path).map_err(|e| NlbacError::io(path, e))?;
    let file_len = bytes.len() as u64;
    let (_, header) = SafeTensors::read_metadata(&bytes).map_err(|e| match e {
        // The crate does not say whether the file is short or long; the
        // header-only reader, which knows the lengths, does.
        SafeTensorError::MetadataIncompleteBuffer => read_header(path, &bytes[..], file_len).err().unwrap_or_else(|| container_error(path, &e, file_len)),
        e => container_error(path, &e, file_len),
    })?;
    let (meta, crate_version) = parse_meta(path, header.metadata().as_ref())?;

    let st = SafeTensors::deserialize(&bytes).map_err(|e| container_error(path, &e, file_len))?;
    let mut tensors = BTreeMap::new();
    for (name, view) in st.iter() {
        if !DType::try_from(view.dtype()).is_ok_and(|d| SUPPORTED_DTYPES.contains(&d)) {
            return Err(NlbacError::checkpoint(path, format!("tensor `{name}` has unsupported dtype {}", view.dtype())));
        }
        let t = view.load(device).map_err(|e| NlbacError::checkpoint(path, format!("cannot load tensor `{name}`: {e}")))?;
        check_finite_while("load", path, name, &t)?;
        tensors.insert(name.to_string(), t);
    }
    Ok(Checkpoint { path: path.to_path_buf(), meta, crate_version, tensors })
}

/// Read only the metadata header of the checkpoint at `path`, without
/// reading the tensor data. The container structure (header, offsets, file
/// length) is still fully validated, with the same errors as [`load`] (but
/// for the safetensors crate's 100 MB cap on headers, which only [`load`]
/// applies; [`save`] never writes more).
pub fn read_metadata_only(path: &Path) -> Result<CheckpointMeta> {
    let file = fs::File::open(path).map_err(|e| NlbacError::io(path, e))?;
    let file_len = file.metadata().map_err(|e| NlbacError::io(path, e))?.len();
    let header = read_header(path, file, file_len)?;
    parse_meta(path, header.metadata().as_ref()).map(|(meta, _)| meta)
}

/// The validated header of the safetensors file of `file_len` bytes that
/// `file` reads from its start.
///
/// The safetensors crate reads a header only out of a buffer holding the
/// whole file (`SafeTensors::read_metadata` checks the buffer's length), and
/// a replay memory is gigabytes; so this reads the 8-byte length prefix
/// itself, lets the crate's own `Metadata` deserializer parse and validate
/// the header straight from the file (dtypes, shapes, contiguous offsets),
/// and makes the crate's last check, that the tensor data ends where the
/// file does.
fn read_header(path: &Path, file: impl Read, file_len: u64) -> Result<Metadata> {
    if file_len < PREFIX_LEN {
        return Err(container_error(path, &SafeTensorError::HeaderTooSmall, file_len));
    }
    let mut file = BufReader::new(file);
    let mut prefix = [0; PREFIX_LEN as usize];
    file.read_exact(&mut prefix).map_err(|e| NlbacError::io(path, e))?;
    let header_len = u64::from_le_bytes(prefix);
    if header_len > file_len - PREFIX_LEN {
        return Err(container_error(path, &SafeTensorError::InvalidHeaderLength, file_len));
    }
    let header: Metadata =
        serde_json::from_reader(file.take(header_len)).map_err(|e| container_error(path, &SafeTensorError::InvalidHeaderDeserialization(e), file_len))?;
    let data_len = file_len - PREFIX_LEN - header_len;
    let described = header.data_len() as u64;
    if described != data_len {
        let problem = if described > data_len { "truncated" } else { "longer than its header describes (trailing bytes)" };
        return Err(NlbacError::SafeTensors {
            path: path.to_path_buf(),
            message: format!("the header describes {described} bytes of tensor data but the file holds {data_len}: the file is {problem}"),
        });
    }
    Ok(header)
}

/// The one-line error for a file of `file_len` bytes that is not a
/// well-formed safetensors file, from the safetensors crate's reason.
fn container_error(path: &Path, e: &SafeTensorError, file_len: u64) -> NlbacError {
    let message = match e {
        SafeTensorError::HeaderTooSmall => {
            let what = if file_len == 0 { "the file is empty".to_string() } else { format!("the file is only {file_len} bytes") };
            format!("{what}: too short to hold a safetensors header (8-byte length prefix); truncated or not a checkpoint")
        }
        SafeTensorError::HeaderTooLarge => {
            "the length prefix declares a header over the safetensors limit (100 MB): the file is corrupt or not a safetensors file".to_string()
        }
        SafeTensorError::InvalidHeaderLength => format!(
            "the length prefix declares a header longer than the {} bytes after it: the file is truncated or not a safetensors file",
            file_len.saturating_sub(PREFIX_LEN)
        ),
        SafeTensorError::InvalidHeader(e) => format!("corrupt header: not valid UTF-8 ({e}); the file is corrupt or not a safetensors file"),
        SafeTensorError::InvalidHeaderDeserialization(e) => format!("corrupt header: {e}; the file is corrupt or not a safetensors file"),
        SafeTensorError::MetadataIncompleteBuffer => {
            "the tensor data does not end where the file does: the file is truncated, or has trailing bytes".to_string()
        }
        e => format!("corrupt header: {e}; the file is corrupt or not a safetensors file"),
    };
    NlbacError::SafeTensors { path: path.to_path_buf(), message }
}

/// Decode and validate the nlbac metadata map.
fn parse_meta(path: &Path, map: Option<&HashMap<String, String>>) -> Result<(CheckpointMeta, String)> {
    let map = map.ok_or_else(|| {
        NlbacError::checkpoint(
            path,
            "not an nlbac checkpoint: the safetensors file has no `__metadata__` header \
             (a plain safetensors file?)",
        )
    })?;
    match map.get(KEY_FORMAT) {
        Some(f) if f == FORMAT => {}
        Some(f) => return Err(NlbacError::checkpoint(path, format!("not an nlbac checkpoint: metadata `format` is {f:?}, expected {FORMAT:?}"))),
        None => return Err(NlbacError::checkpoint(path, "not an nlbac checkpoint: the metadata has no `format` key")),
    }
    let written_by = map.get(KEY_CRATE_VERSION).map(|v| format!(" (written by nlbac {v})")).unwrap_or_default();
    let version_str = get_key(path, map, KEY_FORMAT_VERSION)?;
    let version: u32 = version_str
        .trim()
        .parse()
        .map_err(|_| NlbacError::checkpoint(path, format!("metadata `format_version` is {version_str:?}, not a version number{written_by}")))?;
    if version != FORMAT_VERSION {
        return Err(NlbacError::checkpoint(path, format!("format version {version}, this build reads {FORMAT_VERSION}{written_by}")));
    }
    let crate_version = get_key(path, map, KEY_CRATE_VERSION)?.clone();
    let meta = CheckpointMeta {
        algo: get_key(path, map, KEY_ALGO)?.clone(),
        env: get_key(path, map, KEY_ENV)?.clone(),
        seed: get_u64(path, map, KEY_SEED)?,
        episode: get_u64(path, map, KEY_EPISODE)?,
        step: get_u64(path, map, KEY_STEP)?,
        config: get_json(path, map, KEY_CONFIG)?,
        state: get_json(path, map, KEY_STATE)?,
        numerics: match map.get(KEY_NUMERICS) {
            None => None,
            Some(s) => {
                Some(serde_json::from_str(s).map_err(|e| NlbacError::checkpoint(path, format!("metadata `{KEY_NUMERICS}` is not a numerics record: {e}")))?)
            }
        },
    };
    Ok((meta, crate_version))
}

fn get_key<'m>(path: &Path, map: &'m HashMap<String, String>, key: &str) -> Result<&'m String> {
    map.get(key).ok_or_else(|| NlbacError::checkpoint(path, format!("the metadata has no `{key}` key")))
}

fn get_u64(path: &Path, map: &HashMap<String, String>, key: &str) -> Result<u64> {
    let s = get_key(path, map, key)?;
    s.parse().map_err(|_| NlbacError::checkpoint(path, format!("metadata `{key}` is {s:?}, not an unsigned integer")))
}

fn get_json(path: &Path, map: &HashMap<String, String>, key: &str) -> Result<serde_json::Value> {
    let s = get_key(path, map, key)?;
    serde_json::from_str(s).map_err(|e| NlbacError::checkpoint(path, format!("metadata `{key}` is not valid JSON: {e}")))
}

// ---------------------------------------------------------------------------
// Accessors
// ---------------------------------------------------------------------------

impl Checkpoint {
    /// Err if the checkpoint was written for another algorithm or
    /// environment; the message names both the checkpoint's and the expected
    /// `algo`/`env`.
    pub fn expect_kind(&self, algo: &str, env: &str) -> Result<()> {
        if self.meta.algo == algo && self.meta.env == env {
            return Ok(());
        }
        let mut problems = Vec::new();
        if self.meta.algo != algo {
            problems.push(format!("algo is {:?}, expected {algo:?}", self.meta.algo));
        }
        if self.meta.env != env {
            problems.push(format!("env is {:?}, expected {env:?}", self.meta.env));
        }
        Err(NlbacError::checkpoint(
            &self.path,
            format!("written for algo {:?} on env {:?}, not algo {algo:?} on env {env:?} ({})", self.meta.algo, self.meta.env, problems.join("; ")),
        ))
    }

    /// The tensor called `name`, checked to have exactly `shape` (dims in
    /// stored order; `weight` of an `nn.Linear` is `[out, in]`). The dtype is
    /// whatever was saved.
    ///
    /// A missing name gives [`NlbacError::Checkpoint`] listing a few similar
    /// names; a wrong shape gives [`NlbacError::Shape`] naming the expected
    /// and stored shapes.
    pub fn tensor(&self, name: &str, shape: &[usize]) -> Result<Tensor> {
        let Some(t) = self.tensors.get(name) else {
            return Err(NlbacError::checkpoint(
                &self.path,
                format!("no tensor `{name}` in the checkpoint ({} tensors); {}", self.tensors.len(), self.suggest(name)),
            ));
        };
        if t.dims() != shape {
            return Err(NlbacError::shape(format!("tensor `{name}` in checkpoint {}", self.path.display()), format!("{shape:?}"), format!("{:?}", t.dims())));
        }
        Ok(t.clone())
    }

    /// The `state` metadata as the typed run state `T` (what
    /// [`CheckpointMeta::set_state`] wrote). A missing or malformed field
    /// gives [`NlbacError::Checkpoint`] naming the field: "metadata `state`:
    /// `rng`: RNG state: missing field `stream`".
    pub fn state<T: DeserializeOwned>(&self) -> Result<T> {
        self.parse_state("state", &self.meta.state)
    }

    /// `value`, the part `what` (e.g. `"state.agent"`) of this checkpoint's
    /// state, as `T`; errors as [`Self::state`]'s.
    pub fn parse_state<T: DeserializeOwned>(&self, what: &str, value: &serde_json::Value) -> Result<T> {
        crate::util::from_json_value(value).map_err(|e| NlbacError::checkpoint(&self.path, format!("metadata `{what}`: {e}")))
    }

    /// The tensor called `name`, whatever its shape, if present.
    pub fn get(&self, name: &str) -> Option<&Tensor> {
        self.tensors.get(name)
    }

    /// All tensor names, in sorted order.
    pub fn names(&self) -> impl Iterator<Item = &str> + '_ {
        self.tensors.keys().map(String::as_str)
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    /// True when the checkpoint holds no tensors.
    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }

    /// The named group `prefix`: every tensor whose name starts with
    /// `prefix.`, keyed by the rest of its name (`group("policy")` maps
    /// `policy.linear1.weight` to `linear1.weight`). A trailing `.` on
    /// `prefix` is ignored; an empty prefix returns every tensor. An unknown
    /// prefix gives an empty map.
    pub fn group(&self, prefix: &str) -> BTreeMap<String, Tensor> {
        let prefix = prefix.strip_suffix('.').unwrap_or(prefix);
        if prefix.is_empty() {
            return self.tensors.clone();
        }
        let dotted = format!("{prefix}.");
        self.tensors.range(dotted.clone()..).take_while(|(k, _)| k.starts_with(&dotted)).map(|(k, t)| (k[dotted.len()..].to_string(), t.clone())).collect()
    }

    /// "similar names: a, b, c" (or a sample of the names if none is close).
    fn suggest(&self, name: &str) -> String {
        if self.tensors.is_empty() {
            return "the checkpoint holds no tensors".to_string();
        }
        let mut scored: Vec<(usize, &str)> = self.names().map(|n| (similarity_distance(name, n), n)).collect();
        scored.sort();
        let threshold = (name.chars().count() / 2).max(3);
        let close: Vec<&str> = scored.iter().filter(|(d, _)| *d <= threshold).take(5).map(|&(_, n)| n).collect();
        if close.is_empty() {
            let sample: Vec<&str> = self.names().take(5).collect();
            format!("names include: {}", sample.join(", "))
        } else {
            format!("similar names: {}", close.join(", "))
        }
    }
}

/// Levenshtein distance, except that a name sharing the whole group prefix
/// (`policy.` ...) of `query` is ranked closer.
fn similarity_distance(query: &str, candidate: &str) -> usize {
    let d = strsim::levenshtein(query, candidate);
    let same_group = match (query.split_once('.'), candidate.split_once('.')) {
        (Some((a, _)), Some((b, _))) => a == b,
        _ => false,
    };
    if same_group {
        d.saturating_sub(1)
    } else {
        d
    }
}
