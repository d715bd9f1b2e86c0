//! Checkpoint directories: `manifest.json` (architecture, version, parent,
//! step, evaluation metrics, provenance, normalization statistics, SHA-256 of
//! the weights) next to `weights.safetensors`.
//!
//! Written atomically: both files go into a hidden sibling directory, are
//! fsynced, and the directory is renamed into place, so a reader sees a
//! checkpoint completely or not at all. Loading reads the manifest first,
//! memory-maps the weights, checks the hash over the mapped bytes, refuses
//! non-finite values and builds the policy from exactly those bytes.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::config::ModelConfig;
use crate::encoding::Normalization;
use crate::model::Policy;
use crate::{Error, Result};

/// The manifest file name inside a checkpoint directory.
pub const MANIFEST_FILE: &str = "manifest.json";
/// The weights file name inside a checkpoint directory.
pub const WEIGHTS_FILE: &str = "weights.safetensors";
/// The manifest format this code writes and reads.
pub const FORMAT: u32 = 1;
const MAX_MANIFEST_BYTES: u64 = 1 << 20;

/// How a checkpoint was made, so it can be made again.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Provenance {
    /// The exact command line that produced it.
    pub command: String,
    /// The random seed.
    pub seed: u64,
    /// The scenarios its episodes played, with their weights (absent from
    /// checkpoints written before scenario files).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub scenarios: Vec<TrainedOn>,
}

/// One scenario a checkpoint was trained on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainedOn {
    /// The scenario's name.
    pub name: String,
    /// Where it came from (`built-in 4v3`, a file's path).
    pub source: String,
    /// SHA-256 of its file, hex.
    pub sha256: String,
    /// Its weight in the mix.
    pub weight: f64,
}

/// The checkpoint manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Manifest format, [`FORMAT`].
    pub format: u32,
    /// This checkpoint's version, unique within a deployment (e.g. `cpu-0001`).
    pub version: String,
    /// The version it was trained from, if any.
    pub parent: Option<String>,
    /// Training steps (gradient updates) behind these weights.
    pub step: u64,
    /// Seconds since the Unix epoch when written.
    pub created_unix_s: u64,
    /// The architecture.
    pub config: ModelConfig,
    /// Observation normalization; its `adversary` part is also the
    /// opponent-behaviour statistics the anomaly flag compares against.
    pub normalization: Normalization,
    /// Evaluation metrics by name (e.g. `win_rate.straight_charge`).
    pub eval: BTreeMap<String, f64>,
    /// How it was made.
    pub provenance: Provenance,
    /// Lower-case hex SHA-256 of `weights.safetensors`.
    pub weights_sha256: String,
}

impl Manifest {
    /// A manifest for fresh weights of `config` (hash filled in by [`save`]).
    pub fn new(version: impl Into<String>, config: ModelConfig) -> Self {
        Self {
            format: FORMAT,
            version: version.into(),
            parent: None,
            step: 0,
            created_unix_s: 0,
            config,
            normalization: Normalization::default(),
            eval: BTreeMap::new(),
            provenance: Provenance::default(),
            weights_sha256: String::new(),
        }
    }

    /// Checks the fields a loader relies on.
    pub fn validate(&self) -> Result<()> {
        if self.format != FORMAT {
            return Err(Error::Checkpoint(format!(
                "manifest format {} is not the supported {FORMAT}",
                self.format
            )));
        }
        if self.version.is_empty() || self.version.len() > 128 {
            return Err(Error::Checkpoint(
                "manifest version must be 1 to 128 bytes".into(),
            ));
        }
        if self.weights_sha256.len() != 64
            || !self.weights_sha256.bytes().all(|b| b.is_ascii_hexdigit())
        {
            return Err(Error::Checkpoint(
                "manifest weights_sha256 must be 64 hex digits".into(),
            ));
        }
        self.config.validate()?;
        self.normalization.validate()
    }
}

/// A loaded checkpoint: its manifest and the policy built from its weights.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    /// The manifest.
    pub manifest: Manifest,
    /// The policy.
    pub policy: Policy,
}

fn io(path: &Path, what: &str) -> impl FnOnce(std::io::Error) -> Error {
    let path = path.display().to_string();
    let what = what.to_string();
    move |e| Error::Checkpoint(format!("{what} {path}: {e}"))
}

/// Reads and validates the manifest of the checkpoint at `dir`.
pub fn read_manifest(dir: &Path) -> Result<Manifest> {
    let path = dir.join(MANIFEST_FILE);
    let meta = std::fs::metadata(&path).map_err(io(&path, "cannot read"))?;
    if meta.len() > MAX_MANIFEST_BYTES {
        return Err(Error::Checkpoint(format!(
            "{} is {} bytes, more than the {MAX_MANIFEST_BYTES} allowed",
            path.display(),
            meta.len()
        )));
    }
    let text = std::fs::read_to_string(&path).map_err(io(&path, "cannot read"))?;
    let manifest: Manifest = serde_json::from_str(&text).map_err(|e| {
        Error::Checkpoint(format!("{} is not a valid manifest: {e}", path.display()))
    })?;
    manifest.validate()?;
    Ok(manifest)
}

/// Loads the checkpoint at `dir` onto `device`.
pub fn load(dir: &Path, device: &Device) -> Result<Checkpoint> {
    let manifest = read_manifest(dir)?;
    let path = dir.join(WEIGHTS_FILE);
    let file = File::open(&path).map_err(io(&path, "cannot open"))?;
    // SAFETY: checkpoint directories are immutable once renamed into place
    // (see `save`); the mapping is only read, hashed and copied into tensors
    // before this function returns, and dropped then.
    #[allow(unsafe_code)]
    let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(io(&path, "cannot map"))?;
    let digest = format!("{:x}", Sha256::digest(&mmap[..]));
    if digest != manifest.weights_sha256 {
        return Err(Error::Checkpoint(format!(
            "weights hash mismatch: {} has sha256 {digest}, the manifest says {}",
            path.display(),
            manifest.weights_sha256
        )));
    }
    let tensors = candle_core::safetensors::load_buffer(&mmap[..], device).map_err(|e| {
        Error::Checkpoint(format!("{} is not valid safetensors: {e}", path.display()))
    })?;
    drop(mmap);
    let mut names: Vec<&String> = tensors.keys().collect();
    names.sort();
    for name in names {
        let t = &tensors[name];
        if t.dtype() != DType::F32 {
            return Err(Error::Checkpoint(format!(
                "tensor {name} is {:?}, expected f32",
                t.dtype()
            )));
        }
        let finite = t
            .flatten_all()?
            .to_vec1::<f32>()?
            .iter()
            .all(|v| v.is_finite());
        if !finite {
            return Err(Error::Checkpoint(format!(
                "tensor {name} holds NaN or infinite values"
            )));
        }
    }
    let expected = expected_tensors(&manifest.config)?;
    for (name, shape) in &expected {
        match tensors.get(name) {
            None => {
                return Err(Error::Checkpoint(format!(
                    "tensor {name} is missing for the {} architecture",
                    manifest.config.name
                )))
            }
            Some(t) if t.dims() != &shape[..] => {
                return Err(Error::Checkpoint(format!(
                    "tensor {name} has shape {:?}, the architecture needs {shape:?}",
                    t.dims()
                )))
            }
            Some(_) => {}
        }
    }
    if let Some(extra) = tensors.keys().find(|k| !expected.contains_key(*k)) {
        return Err(Error::Checkpoint(format!(
            "tensor {extra} does not belong to the {} architecture",
            manifest.config.name
        )));
    }
    let vb = VarBuilder::from_tensors(tensors, DType::F32, device);
    let policy =
        Policy::new(&manifest.config, vb)?.with_normalization(manifest.normalization.clone())?;
    Ok(Checkpoint { manifest, policy })
}

/// Every tensor name and shape the architecture `cfg` has.
pub fn expected_tensors(cfg: &ModelConfig) -> Result<HashMap<String, Vec<usize>>> {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    Policy::new(cfg, vb)?;
    let data = vm
        .data()
        .lock()
        .map_err(|_| Error::Checkpoint("var map poisoned".into()))?;
    Ok(data
        .iter()
        .map(|(k, v)| (k.clone(), v.dims().to_vec()))
        .collect())
}

/// Fresh weights for `cfg`, a pure function of `seed`: linear weights
/// uniform in `+-1/sqrt(fan_in)` (PyTorch's default), biases zero, layer
/// norms identity, positional and empty-set embeddings normal(0, 0.02).
pub fn seeded_weights(cfg: &ModelConfig, seed: u64) -> Result<VarMap> {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    Policy::new(cfg, vb)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let data = vm
        .data()
        .lock()
        .map_err(|_| Error::Checkpoint("var map poisoned".into()))?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let var = &data[name];
        let dims = var.dims().to_vec();
        let n: usize = dims.iter().product();
        let is_norm = name.contains(".ln1.") || name.contains(".ln2.") || name.contains("norm.");
        let values: Vec<f32> = if is_norm {
            let v = if name.ends_with("weight") { 1.0 } else { 0.0 };
            vec![v; n]
        } else if name.ends_with(".pos") || name.ends_with(".empty") {
            (0..n)
                .map(|_| 0.02 * rng.sample::<f32, _>(rand_distr::StandardNormal))
                .collect()
        } else if name.ends_with("bias") {
            vec![0.0; n]
        } else {
            let fan_in = *dims.last().unwrap_or(&1) as f32;
            let bound = 1.0 / fan_in.sqrt();
            (0..n).map(|_| rng.random_range(-bound..bound)).collect()
        };
        var.set(&Tensor::from_vec(values, dims, &Device::Cpu)?)?;
    }
    drop(data);
    Ok(vm)
}

/// Fsyncs the directory `dir`, so that a rename, link or new file in it
/// survives a crash: the checkpoint writer's last step, and the trainer's
/// episode store's after it links an upload into place.
pub fn sync_dir(dir: &Path) -> std::io::Result<()> {
    File::open(dir).and_then(|f| f.sync_all())
}

/// Writes `weights` with `manifest` (its hash and time filled in here) as the
/// checkpoint directory `dir`, atomically. Fails if `dir` exists.
pub fn save(dir: &Path, manifest: Manifest, weights: &VarMap) -> Result<Manifest> {
    save_with(dir, manifest, weights, &[])
}

/// [`save`], plus `extras` (file name, bytes) written into the same directory
/// before it appears: the trainer keeps its resumable state (critics,
/// optimizer moments, counters) there. Loaders ignore files they do not know.
pub fn save_with(
    dir: &Path,
    mut manifest: Manifest,
    weights: &VarMap,
    extras: &[(&str, &[u8])],
) -> Result<Manifest> {
    if let Some((name, _)) = extras.iter().find(|(n, _)| {
        *n == WEIGHTS_FILE || *n == MANIFEST_FILE || n.contains('/') || n.starts_with('.')
    }) {
        return Err(Error::Checkpoint(format!(
            "extra checkpoint file name {name:?} is reserved or not a plain name"
        )));
    }
    if dir.exists() {
        return Err(Error::Checkpoint(format!(
            "{} already exists; checkpoints are immutable",
            dir.display()
        )));
    }
    let parent = dir
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(io(parent, "cannot create"))?;
    let name = dir
        .file_name()
        .ok_or_else(|| Error::Checkpoint(format!("{} has no file name", dir.display())))?
        .to_string_lossy();
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    let tmp: PathBuf = parent.join(format!(
        ".{name}.tmp-{}-{}",
        std::process::id(),
        nanos.as_nanos()
    ));
    std::fs::create_dir(&tmp).map_err(io(&tmp, "cannot create"))?;
    let result = (|| {
        let weights_path = tmp.join(WEIGHTS_FILE);
        weights.save(&weights_path)?;
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&weights_path, std::fs::Permissions::from_mode(0o644))
                .map_err(io(&weights_path, "cannot set permissions of"))?;
        }
        let bytes = std::fs::read(&weights_path).map_err(io(&weights_path, "cannot read"))?;
        manifest.weights_sha256 = format!("{:x}", Sha256::digest(&bytes));
        manifest.created_unix_s = nanos.as_secs();
        manifest.format = FORMAT;
        manifest.validate()?;
        File::open(&weights_path)
            .and_then(|f| f.sync_all())
            .map_err(io(&weights_path, "cannot sync"))?;
        for (name, bytes) in extras {
            let path = tmp.join(name);
            let mut f = File::create(&path).map_err(io(&path, "cannot create"))?;
            f.write_all(bytes)
                .and_then(|_| f.sync_all())
                .map_err(io(&path, "cannot write"))?;
        }
        let manifest_path = tmp.join(MANIFEST_FILE);
        let mut f = File::create(&manifest_path).map_err(io(&manifest_path, "cannot create"))?;
        let json = serde_json::to_vec_pretty(&manifest)
            .map_err(|e| Error::Checkpoint(format!("cannot encode manifest: {e}")))?;
        f.write_all(&json)
            .and_then(|_| f.sync_all())
            .map_err(io(&manifest_path, "cannot write"))?;
        sync_dir(&tmp).map_err(io(&tmp, "cannot sync"))?;
        std::fs::rename(&tmp, dir).map_err(io(dir, "cannot rename into"))?;
        sync_dir(parent).map_err(io(parent, "cannot sync"))
    })();
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result.map(|_| manifest)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path) -> Manifest {
        let cfg = ModelConfig::cpu();
        let vm = seeded_weights(&cfg, 7).unwrap();
        save(dir, Manifest::new("t-1", cfg), &vm).unwrap()
    }

    #[test]
    fn round_trip_and_seeded_weights_are_reproducible() {
        let tmp = tempfile::tempdir().unwrap();
        let a = write(&tmp.path().join("a"));
        let b = write(&tmp.path().join("b"));
        assert_eq!(a.weights_sha256, b.weights_sha256, "same seed, same bytes");
        let ck = load(&tmp.path().join("a"), &Device::Cpu).unwrap();
        assert_eq!(ck.manifest.version, "t-1");
        // No temporary directory is left behind.
        let left: Vec<_> = std::fs::read_dir(tmp.path()).unwrap().collect();
        assert_eq!(left.len(), 2);
    }

    #[test]
    fn a_flipped_bit_is_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("a");
        write(&dir);
        let path = dir.join(WEIGHTS_FILE);
        let mut bytes = std::fs::read(&path).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 0x10;
        std::fs::write(&path, bytes).unwrap();
        let err = load(&dir, &Device::Cpu).unwrap_err().to_string();
        assert!(err.contains("hash mismatch"), "{err}");
    }

    #[test]
    fn existing_directories_are_never_overwritten() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("a");
        write(&dir);
        let cfg = ModelConfig::cpu();
        let vm = seeded_weights(&cfg, 8).unwrap();
        assert!(save(&dir, Manifest::new("t-2", cfg), &vm).is_err());
    }
}
