//! Detector bundles (docs/bundle-format.md): a manifest and a TorchScript module, verified by
//! hash and a warm-up inference before they serve.

use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::Deserialize;
use sha2::{Digest, Sha256};

use crate::device::ComputeDevice;
use crate::error::BundleError;
use crate::scoring::{self, ScoringModule};

pub const SCHEMA_VERSION: u32 = 1;
pub const MANIFEST_FILE: &str = "manifest.json";
/// Most planned actions per step a bundle may declare: a diffusion policy's chunk is 8-16 long,
/// and every buffered step of every session holds its plan.
pub const MAX_PLAN_STEPS: usize = 64;
/// Most monitor sensor channels a bundle may declare, and the longest name of one: the names go
/// into every session's opening answer and into refusal details.
pub const MAX_SENSORS: usize = 32;
pub const MAX_SENSOR_NAME_BYTES: usize = 64;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Aggregation {
    Instantaneous,
    RunningMax,
}

impl Aggregation {
    /// Folds a new raw prefix score into the running aggregate.
    pub fn fold(self, previous: Option<f32>, raw: f32) -> f32 {
        match (self, previous) {
            (Aggregation::RunningMax, Some(prev)) => prev.max(raw),
            _ => raw,
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
pub struct Calibration {
    pub method: String,
    pub alpha: f64,
    pub n_episodes: u32,
    pub source: String,
    pub thresholds: Vec<f32>,
    /// Episodes of `n_episodes` that set the conformal quantile; absent in older bundles.
    #[serde(default)]
    pub n_conformal: Option<u32>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Manifest {
    pub schema_version: u32,
    pub kind: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub max_horizon: usize,
    pub aggregation: Aggregation,
    pub module_file: String,
    pub module_sha256: String,
    pub torch_version: String,
    pub calibration: Option<Calibration>,
    /// Rows of the policy's planned chunk the module reads with every step; 0 (older bundles):
    /// none.
    #[serde(default)]
    pub plan_steps: usize,
    /// Names of the monitor sensor channels the module reads with every step, in the order of
    /// its obs columns; empty (older bundles): none.
    #[serde(default)]
    pub sensors: Vec<String>,
}

impl Manifest {
    pub fn parse(text: &str, path: &Path) -> Result<Self, BundleError> {
        let manifest: Manifest = serde_json::from_str(text)
            .map_err(|source| BundleError::ManifestSyntax { path: path.to_owned(), source })?;
        manifest.validate()?;
        Ok(manifest)
    }

    fn validate(&self) -> Result<(), BundleError> {
        let invalid = |m: String| Err(BundleError::ManifestInvalid(m));
        if self.schema_version != SCHEMA_VERSION {
            return Err(BundleError::UnsupportedSchema {
                found: self.schema_version,
                supported: SCHEMA_VERSION,
            });
        }
        if self.obs_dim == 0 || self.act_dim == 0 || self.max_horizon == 0 {
            return invalid("obs_dim, act_dim and max_horizon must be >= 1".into());
        }
        if self.plan_steps > MAX_PLAN_STEPS {
            return invalid(format!("plan_steps {} outside 0..={MAX_PLAN_STEPS}", self.plan_steps));
        }
        if self.act_dim.checked_mul(1 + self.plan_steps).is_none() {
            return invalid(format!("act_dim {} x (1 + plan_steps {}) overflows", self.act_dim, self.plan_steps));
        }
        self.validate_sensors()?;
        // The module must sit inside the bundle directory: no paths, no parent references.
        if self.module_file.is_empty()
            || self.module_file.contains(['/', '\\'])
            || self.module_file.starts_with('.')
        {
            return invalid(format!("module_file `{}` must be a plain file name", self.module_file));
        }
        if self.module_sha256.len() != 64 || !self.module_sha256.bytes().all(|b| b.is_ascii_hexdigit()) {
            return invalid("module_sha256 must be 64 hex digits".into());
        }
        if let Some(cal) = &self.calibration {
            if cal.thresholds.len() != self.max_horizon {
                return invalid(format!(
                    "{} thresholds for a horizon of {} steps",
                    cal.thresholds.len(),
                    self.max_horizon
                ));
            }
            if !cal.thresholds.iter().all(|t| t.is_finite()) {
                return invalid("thresholds must be finite".into());
            }
            if !(cal.alpha > 0.0 && cal.alpha < 1.0) {
                return invalid(format!("alpha {} outside (0, 1)", cal.alpha));
            }
            if let Some(n) = cal.n_conformal {
                if n == 0 || n > cal.n_episodes {
                    return invalid(format!("n_conformal {n} outside 1..={}", cal.n_episodes));
                }
            }
        }
        Ok(())
    }

    /// The sensor list: a client is told to send one value per name, in order, so a name must
    /// say which channel it is (not empty, not repeated).
    fn validate_sensors(&self) -> Result<(), BundleError> {
        let invalid = |m: String| Err(BundleError::ManifestInvalid(m));
        if self.sensors.len() > MAX_SENSORS {
            return invalid(format!("{} sensors, at most {MAX_SENSORS}", self.sensors.len()));
        }
        for (i, name) in self.sensors.iter().enumerate() {
            if name.is_empty() {
                return invalid(format!("sensors[{i}] is empty: every sensor channel needs a name"));
            }
            if name.len() > MAX_SENSOR_NAME_BYTES {
                return invalid(format!("sensors[{i}] is {} bytes long, at most {MAX_SENSOR_NAME_BYTES}", name.len()));
            }
            if let Some(first) = self.sensors[..i].iter().position(|earlier| earlier == name) {
                return invalid(format!("sensors[{i}] `{name}` repeats sensors[{first}]"));
            }
        }
        if self.obs_dim.checked_add(self.sensor_dim()).is_none() {
            return invalid(format!("obs_dim {} + {} sensors overflows", self.obs_dim, self.sensor_dim()));
        }
        Ok(())
    }

    /// The threshold in force at step `index`, if calibrated.
    pub fn threshold(&self, index: usize) -> Option<f32> {
        self.calibration.as_ref().and_then(|c| c.thresholds.get(index).copied())
    }

    /// Values of one step's planned chunk (`plan_steps x act_dim`; 0: the module reads none).
    pub fn plan_width(&self) -> usize {
        self.act_dim * self.plan_steps
    }

    /// Width of one row of the module's `act` input: the executed action, then its plan.
    pub fn act_width(&self) -> usize {
        self.act_dim + self.plan_width()
    }

    /// Values of one step's sensor readings (0: the module reads none).
    pub fn sensor_dim(&self) -> usize {
        self.sensors.len()
    }

    /// Width of one row of the module's `obs` input: the observation, then its sensor readings.
    pub fn obs_width(&self) -> usize {
        self.obs_dim + self.sensor_dim()
    }
}

#[cfg(test)]
impl Manifest {
    /// A valid manifest for unit tests of the logic that only reads one; calibrated when
    /// `thresholds` are given (one per step of `max_horizon`).
    pub fn for_tests(obs_dim: usize, act_dim: usize, max_horizon: usize, aggregation: Aggregation, thresholds: Option<Vec<f32>>) -> Self {
        Manifest {
            schema_version: SCHEMA_VERSION,
            kind: "test".into(),
            obs_dim,
            act_dim,
            max_horizon,
            aggregation,
            module_file: "module.pt".into(),
            module_sha256: "0".repeat(64),
            torch_version: "2.13.0".into(),
            calibration: thresholds.map(|thresholds| Calibration {
                method: "functional_conformal".into(),
                alpha: 0.1,
                n_episodes: 20,
                source: "demonstrations".into(),
                thresholds,
                n_conformal: Some(10),
            }),
            plan_steps: 0,
            sensors: Vec::new(),
        }
    }

    /// The same manifest for a module that reads `plan_steps` planned actions with every step.
    pub fn with_plan_steps(self, plan_steps: usize) -> Self {
        Manifest { plan_steps, ..self }
    }

    /// The same manifest for a module that reads these monitor sensor channels with every step.
    pub fn with_sensors(self, sensors: &[&str]) -> Self {
        Manifest { sensors: sensors.iter().map(|&name| name.to_owned()).collect(), ..self }
    }
}

/// A loaded, verified and warmed-up detector. The module is shared with the inference pool's
/// jobs, which need nothing else of the detector.
pub struct Detector {
    pub name: String,
    pub manifest: Manifest,
    pub module: Arc<ScoringModule>,
}

/// What start-up made of one bundle directory.
pub enum LoadOutcome {
    Loaded(Arc<Detector>),
    Refused { name: String, path: PathBuf, error: BundleError },
}

/// Loads every bundle directory under `models_dir`, in name order. A bad bundle is refused with
/// its reason and never stops the others from loading.
pub fn load_models_dir(models_dir: &Path, device: ComputeDevice) -> Result<Vec<LoadOutcome>, BundleError> {
    let entries = std::fs::read_dir(models_dir)
        .map_err(|source| BundleError::Io { path: models_dir.to_owned(), source })?;
    let mut dirs: Vec<PathBuf> = entries
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.is_dir() && !is_hidden(p))
        .collect();
    dirs.sort();
    let root = models_dir
        .canonicalize()
        .map_err(|source| BundleError::Io { path: models_dir.to_owned(), source })?;
    Ok(dirs
        .into_iter()
        .map(|path| {
            let name = path.file_name().unwrap_or_default().to_string_lossy().into_owned();
            match confine(&path, &root).and_then(|real| load_bundle(&name, &real, device)) {
                Ok(detector) => LoadOutcome::Loaded(Arc::new(detector)),
                Err(error) => LoadOutcome::Refused { name, path, error },
            }
        })
        .collect())
}

/// The real path of `path` if it lies inside `root` (a symlink may point elsewhere inside; one
/// that leaves it is refused).
fn confine(path: &Path, root: &Path) -> Result<PathBuf, BundleError> {
    let real = path.canonicalize().map_err(|source| BundleError::Io { path: path.to_owned(), source })?;
    if real.starts_with(root) {
        Ok(real)
    } else {
        Err(BundleError::OutsideModelsDir { path: path.to_owned(), target: real, root: root.to_owned() })
    }
}

fn is_hidden(path: &Path) -> bool {
    // write_bundle stages bundles in hidden sibling directories before renaming them.
    path.file_name().is_some_and(|n| n.to_string_lossy().starts_with('.'))
}

/// Reads, verifies and warms up one bundle on `device`. The module is loaded from the very bytes
/// that were hashed, so the file cannot change between check and load.
pub fn load_bundle(name: &str, dir: &Path, device: ComputeDevice) -> Result<Detector, BundleError> {
    let manifest_path = dir.join(MANIFEST_FILE);
    let text = std::fs::read_to_string(&manifest_path)
        .map_err(|source| BundleError::Io { path: manifest_path.clone(), source })?;
    let manifest = Manifest::parse(&text, &manifest_path)?;

    let module_path = dir.join(&manifest.module_file);
    // The manifest and the module must really be files of this bundle directory.
    let real_dir = dir.canonicalize().map_err(|source| BundleError::Io { path: dir.to_owned(), source })?;
    confine(&manifest_path, &real_dir)?;
    confine(&module_path, &real_dir)?;
    let bytes = std::fs::read(&module_path)
        .map_err(|source| BundleError::Io { path: module_path.clone(), source })?;
    let actual = hex::encode(Sha256::digest(&bytes));
    if !actual.eq_ignore_ascii_case(&manifest.module_sha256) {
        return Err(BundleError::HashMismatch { expected: manifest.module_sha256.clone(), actual });
    }
    let module = tch::CModule::load_data_on_device(&mut Cursor::new(bytes), device.torch()).map_err(BundleError::Load)?;
    let module = ScoringModule::new(module, manifest.obs_width(), manifest.act_width()).on_device(device.torch());
    // A module whose ops or constants cannot run on the device fails here, with libtorch's reason.
    scoring::warm_up(&module, manifest.max_horizon).map_err(|source| match device {
        ComputeDevice::Cpu => BundleError::WarmUp(source),
        ComputeDevice::Cuda(_) => BundleError::WarmUpOnDevice { device, source },
    })?;
    Ok(Detector { name: name.to_owned(), manifest, module: Arc::new(module) })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn manifest_json(extra: &str) -> String {
        format!(
            r#"{{"schema_version": 1, "kind": "k", "obs_dim": 3, "act_dim": 2, "max_horizon": 4,
               "aggregation": "running_max", "module_file": "module.pt",
               "module_sha256": "{}", "torch_version": "2.13.0", "training": {{"seed": 1}}{extra}}}"#,
            "a".repeat(64)
        )
    }

    #[test]
    fn parses_uncalibrated_manifest_and_ignores_training() {
        let m = Manifest::parse(&manifest_json(r#", "calibration": null"#), Path::new("m")).unwrap();
        assert_eq!(m.aggregation, Aggregation::RunningMax);
        assert!(m.calibration.is_none());
        assert_eq!(m.threshold(0), None);
    }

    #[test]
    fn thresholds_must_cover_the_horizon() {
        let cal = r#", "calibration": {"method": "functional_conformal", "alpha": 0.1,
                     "n_episodes": 20, "source": "demonstrations", "thresholds": [1, 2, 3]}"#;
        let err = Manifest::parse(&manifest_json(cal), Path::new("m")).unwrap_err();
        assert!(err.to_string().contains("3 thresholds for a horizon of 4"), "{err}");
    }

    #[test]
    fn calibrated_threshold_by_step() {
        let cal = r#", "calibration": {"method": "functional_conformal", "alpha": 0.1,
                     "n_episodes": 20, "source": "rollouts", "thresholds": [1, 2, 3, 4]}"#;
        let m = Manifest::parse(&manifest_json(cal), Path::new("m")).unwrap();
        assert_eq!(m.threshold(2), Some(3.0));
        assert_eq!(m.threshold(4), None);
    }

    #[test]
    fn conformal_count_is_optional_but_must_fit_the_calibration() {
        let cal = |extra: &str| {
            format!(
                r#", "calibration": {{"method": "functional_conformal", "alpha": 0.1,
                     "n_episodes": 20, "source": "rollouts", "thresholds": [1, 2, 3, 4]{extra}}}"#
            )
        };
        let older = Manifest::parse(&manifest_json(&cal("")), Path::new("m")).unwrap();
        assert_eq!(older.calibration.unwrap().n_conformal, None);
        let m = Manifest::parse(&manifest_json(&cal(r#", "n_conformal": 10"#)), Path::new("m")).unwrap();
        assert_eq!(m.calibration.unwrap().n_conformal, Some(10));
        for bad in ["0", "21"] {
            let err = Manifest::parse(&manifest_json(&cal(&format!(r#", "n_conformal": {bad}"#))), Path::new("m"))
                .unwrap_err();
            assert!(err.to_string().contains(&format!("n_conformal {bad} outside 1..=20")), "{err}");
        }
    }

    #[test]
    fn plan_steps_default_to_none_and_widen_the_modules_act_rows() {
        let older = Manifest::parse(&manifest_json(""), Path::new("m")).unwrap();
        assert_eq!((older.plan_steps, older.plan_width(), older.act_width()), (0, 0, 2));
        let m = Manifest::parse(&manifest_json(r#", "plan_steps": 3"#), Path::new("m")).unwrap();
        assert_eq!((m.plan_steps, m.plan_width(), m.act_width()), (3, 6, 8));
        assert!(Manifest::parse(&manifest_json(r#", "plan_steps": 64"#), Path::new("m")).is_ok());
        let err = Manifest::parse(&manifest_json(r#", "plan_steps": 65"#), Path::new("m")).unwrap_err();
        assert!(err.to_string().contains("plan_steps 65 outside 0..=64"), "{err}");
        assert!(matches!(
            Manifest::parse(&manifest_json(r#", "plan_steps": -1"#), Path::new("m")),
            Err(BundleError::ManifestSyntax { .. })
        ));
        let huge = manifest_json(r#", "plan_steps": 2"#).replace(r#""act_dim": 2"#, &format!(r#""act_dim": {}"#, usize::MAX / 2));
        assert!(matches!(Manifest::parse(&huge, Path::new("m")), Err(BundleError::ManifestInvalid(_))));
    }

    #[test]
    fn sensors_default_to_none_and_widen_the_modules_obs_rows() {
        let older = Manifest::parse(&manifest_json(""), Path::new("m")).unwrap();
        assert_eq!((older.sensors.clone(), older.sensor_dim(), older.obs_width()), (Vec::<String>::new(), 0, 3));
        let none = Manifest::parse(&manifest_json(r#", "sensors": []"#), Path::new("m")).unwrap();
        assert_eq!((none.sensor_dim(), none.obs_width()), (0, 3));
        let m = Manifest::parse(&manifest_json(r#", "sensors": ["contact_force", "tool_clearance"]"#), Path::new("m")).unwrap();
        assert_eq!(m.sensors, ["contact_force", "tool_clearance"]);
        assert_eq!((m.sensor_dim(), m.obs_width(), m.act_width()), (2, 5, 2), "act rows are not widened");
        let names = |n: usize| (0..n).map(|i| format!("\"s{i}\"")).collect::<Vec<_>>().join(", ");
        assert_eq!(Manifest::parse(&manifest_json(&format!(r#", "sensors": [{}]"#, names(32))), Path::new("m")).unwrap().sensor_dim(), 32);
        let longest = "x".repeat(64);
        assert!(Manifest::parse(&manifest_json(&format!(r#", "sensors": ["{longest}"]"#)), Path::new("m")).is_ok());

        let refused = |sensors: String| Manifest::parse(&manifest_json(&format!(r#", "sensors": {sensors}"#)), Path::new("m")).unwrap_err();
        for (sensors, message) in [
            (format!("[{}]", names(33)), "invalid manifest: 33 sensors, at most 32".to_owned()),
            (r#"["force", "clearance", "force"]"#.to_owned(), "invalid manifest: sensors[2] `force` repeats sensors[0]".to_owned()),
            (r#"["force", ""]"#.to_owned(), "invalid manifest: sensors[1] is empty: every sensor channel needs a name".to_owned()),
            (format!(r#"["{longest}y"]"#), "invalid manifest: sensors[0] is 65 bytes long, at most 64".to_owned()),
        ] {
            let err = refused(sensors.clone());
            assert!(matches!(err, BundleError::ManifestInvalid(_)), "{sensors}: {err}");
            assert_eq!(err.to_string(), message, "{sensors}");
        }
        for malformed in [r#"["force", 3]"#, r#""force""#, "2"] {
            assert!(matches!(refused(malformed.to_owned()), BundleError::ManifestSyntax { .. }), "{malformed}");
        }
        let huge = manifest_json(r#", "sensors": ["force"]"#).replace(r#""obs_dim": 3"#, &format!(r#""obs_dim": {}"#, usize::MAX));
        assert!(matches!(Manifest::parse(&huge, Path::new("m")), Err(BundleError::ManifestInvalid(_))));
    }

    #[test]
    fn refuses_unknown_schema_and_escaping_module_path() {
        let text = manifest_json("").replace(r#""schema_version": 1"#, r#""schema_version": 7"#);
        assert!(matches!(
            Manifest::parse(&text, Path::new("m")),
            Err(BundleError::UnsupportedSchema { found: 7, .. })
        ));
        let text = manifest_json("").replace(r#""module.pt""#, r#""../../etc/passwd""#);
        assert!(matches!(Manifest::parse(&text, Path::new("m")), Err(BundleError::ManifestInvalid(_))));
    }

    #[test]
    fn malformed_json_names_the_file() {
        let err = Manifest::parse("{not json", Path::new("/models/x/manifest.json")).unwrap_err();
        assert!(err.to_string().contains("/models/x/manifest.json"), "{err}");
    }

    #[test]
    fn symlinks_leaving_the_models_dir_are_refused() {
        let outside = tempfile::tempdir().unwrap();
        let models = tempfile::tempdir().unwrap();
        std::fs::create_dir(outside.path().join("elsewhere")).unwrap();
        std::fs::write(outside.path().join("elsewhere").join(MANIFEST_FILE), manifest_json("")).unwrap();
        std::os::unix::fs::symlink(outside.path().join("elsewhere"), models.path().join("escapee")).unwrap();
        // A bundle whose module file is a symlink to a file outside its directory.
        let bundle = models.path().join("sneaky");
        std::fs::create_dir(&bundle).unwrap();
        std::fs::write(bundle.join(MANIFEST_FILE), manifest_json(r#", "calibration": null"#)).unwrap();
        std::fs::write(outside.path().join("secret"), b"not yours").unwrap();
        std::os::unix::fs::symlink(outside.path().join("secret"), bundle.join("module.pt")).unwrap();

        let outcomes = load_models_dir(models.path(), ComputeDevice::Cpu).unwrap();
        let refused: Vec<_> = outcomes
            .iter()
            .map(|o| match o {
                LoadOutcome::Refused { name, error, .. } => (name.clone(), error.to_string()),
                LoadOutcome::Loaded(d) => panic!("{} loaded", d.name),
            })
            .collect();
        assert_eq!(refused.len(), 2);
        for (name, error) in refused {
            assert!(error.contains("outside"), "{name}: {error}");
        }
    }

    #[test]
    fn running_max_folds_and_instantaneous_replaces() {
        assert_eq!(Aggregation::RunningMax.fold(Some(3.0), 1.0), 3.0);
        assert_eq!(Aggregation::RunningMax.fold(None, 1.0), 1.0);
        assert_eq!(Aggregation::Instantaneous.fold(Some(3.0), 1.0), 1.0);
    }
}
