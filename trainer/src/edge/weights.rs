//! The shore's side of a checkpoint in federated training: a checkpoint's
//! weights out as an `.npz` file (one array per tensor by name, what the
//! Flower ServerApp holds as its global `ArrayRecord`), and an `.npz` of
//! aggregated weights back in as a servable checkpoint with the manifest
//! of the one it came from (architecture, doctrine, normalization), checked
//! as the service checks a checkpoint before it would be written.
//! `trainer export-weights` and `trainer import-weights` call these from
//! the ServerApp.

use std::collections::HashMap;
use std::path::Path;

use anyhow::Context;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;
use policy::checkpoint::{self, Manifest};

/// Writes the weights of the checkpoint at `dir` (hash and architecture
/// checked by loading it) to `out` as `.npz`.
pub fn export(dir: &Path, out: &Path) -> anyhow::Result<usize> {
    checkpoint::load(dir, &Device::Cpu).with_context(|| format!("checkpoint {}", dir.display()))?;
    let tensors = candle_core::safetensors::load(dir.join(checkpoint::WEIGHTS_FILE), &Device::Cpu)?;
    let mut named: Vec<(&String, &Tensor)> = tensors.iter().collect();
    named.sort_by(|a, b| a.0.cmp(b.0));
    let tmp = out.with_extension("npz.tmp");
    Tensor::write_npz(&named, &tmp)?;
    std::fs::rename(&tmp, out).with_context(|| format!("cannot write {}", out.display()))?;
    Ok(named.len())
}

/// What [`import`] writes besides the weights.
#[derive(Debug, Clone)]
pub struct Imported<'a> {
    /// The new checkpoint's version.
    pub version: &'a str,
    /// Its step (updates behind it).
    pub step: u64,
    /// The command, for provenance.
    pub command: String,
}

/// Writes the weights in `npz` as a checkpoint at `out` with `like`'s
/// manifest (architecture, doctrine, normalization; `like` becomes the
/// parent, its evaluation is dropped). Weights of another architecture,
/// of another dtype or not finite are refused, naming the tensor.
pub fn import(
    like: &Path,
    npz: &Path,
    out: &Path,
    what: &Imported<'_>,
) -> anyhow::Result<Manifest> {
    let base = checkpoint::read_manifest(like)
        .with_context(|| format!("checkpoint {}", like.display()))?;
    let arrays: HashMap<String, Tensor> = Tensor::read_npz(npz)
        .with_context(|| format!("cannot read {}", npz.display()))?
        .into_iter()
        .collect();
    let expected = checkpoint::expected_tensors(&base.config)?;
    let vm = VarMap::new();
    {
        let mut data = vm
            .data()
            .lock()
            .map_err(|_| anyhow::anyhow!("var map poisoned"))?;
        let mut names: Vec<&String> = expected.keys().collect();
        names.sort();
        for name in names {
            let shape = &expected[name];
            let t = arrays.get(name).ok_or_else(|| {
                anyhow::anyhow!(
                    "{}: no tensor {name} of the {} architecture",
                    npz.display(),
                    base.config.name
                )
            })?;
            anyhow::ensure!(
                t.dims() == shape.as_slice(),
                "{}: {name} is {:?}, the architecture's {shape:?}",
                npz.display(),
                t.dims()
            );
            anyhow::ensure!(
                t.dtype() == DType::F32,
                "{}: {name} is {:?}, not f32",
                npz.display(),
                t.dtype()
            );
            let finite = t
                .flatten_all()?
                .to_vec1::<f32>()?
                .iter()
                .all(|x| x.is_finite());
            anyhow::ensure!(
                finite,
                "{}: {name} holds a value that is not finite",
                npz.display()
            );
            data.insert(name.clone(), Var::from_tensor(t)?);
        }
        if let Some(extra) = arrays.keys().find(|k| !expected.contains_key(*k)) {
            anyhow::bail!(
                "{}: {extra} is not a tensor of the {} architecture",
                npz.display(),
                base.config.name
            );
        }
    }
    let mut manifest = Manifest::new(what.version, base.config.clone());
    manifest.parent = Some(base.version.clone());
    manifest.step = what.step;
    manifest.normalization = base.normalization.clone();
    manifest.provenance = base.provenance.clone();
    manifest.provenance.command.clone_from(&what.command);
    let written = checkpoint::save(out, manifest, &vm)?;
    checkpoint::load(out, &Device::Cpu)
        .with_context(|| format!("the new checkpoint {}", out.display()))?;
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn default_checkpoint() -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../checkpoints/default")
    }

    #[test]
    fn weights_go_out_and_back_in_unchanged() {
        let dir = tempfile::tempdir().unwrap();
        let npz = dir.path().join("w.npz");
        let n = export(&default_checkpoint(), &npz).unwrap();
        assert!(n > 10);
        let out = dir.path().join("back");
        let what = Imported {
            version: "fed-r0001",
            step: 7,
            command: "test".into(),
        };
        let m = import(&default_checkpoint(), &npz, &out, &what).unwrap();
        let base = checkpoint::read_manifest(&default_checkpoint()).unwrap();
        assert_eq!(m.weights_sha256.len(), 64);
        assert_eq!(m.parent.as_deref(), Some(base.version.as_str()));
        assert_eq!(m.normalization, base.normalization);
        let a = candle_core::safetensors::load(
            default_checkpoint().join(checkpoint::WEIGHTS_FILE),
            &Device::Cpu,
        )
        .unwrap();
        let b = candle_core::safetensors::load(out.join(checkpoint::WEIGHTS_FILE), &Device::Cpu)
            .unwrap();
        let values = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (name, t) in &a {
            assert_eq!(values(t), values(&b[name]), "{name}");
        }
    }

    #[test]
    fn weights_of_another_shape_or_not_finite_are_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let npz = dir.path().join("w.npz");
        export(&default_checkpoint(), &npz).unwrap();
        let mut arrays: Vec<(String, Tensor)> = Tensor::read_npz(&npz).unwrap();
        arrays.sort_by(|a, b| a.0.cmp(&b.0));
        let what = Imported {
            version: "x",
            step: 0,
            command: String::new(),
        };
        let name = arrays[0].0.clone();

        let mut wrong = arrays.clone();
        wrong[0].1 = Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap();
        let p = dir.path().join("wrong.npz");
        Tensor::write_npz(
            &wrong
                .iter()
                .map(|(n, t)| (n.as_str(), t))
                .collect::<Vec<_>>(),
            &p,
        )
        .unwrap();
        let e = import(&default_checkpoint(), &p, &dir.path().join("a"), &what).unwrap_err();
        assert!(format!("{e:#}").contains(&name), "{e:#}");

        let mut nan = arrays.clone();
        let shape = nan[0].1.dims().to_vec();
        nan[0].1 = Tensor::full(f32::NAN, shape, &Device::Cpu).unwrap();
        let p = dir.path().join("nan.npz");
        Tensor::write_npz(
            &nan.iter().map(|(n, t)| (n.as_str(), t)).collect::<Vec<_>>(),
            &p,
        )
        .unwrap();
        let e = import(&default_checkpoint(), &p, &dir.path().join("b"), &what).unwrap_err();
        assert!(format!("{e:#}").contains("not finite"), "{e:#}");
        assert!(!dir.path().join("a").exists() && !dir.path().join("b").exists());
    }
}
