//! Keeping training, tuning and evaluation patients apart.
//!
//! A phantom patient is its generator family and per-case seed: the same
//! `(family, seed)` gives the same anatomy at any grid preset (the `small`
//! training cases and the `standard` evaluation cases of one seed are one
//! patient imaged twice). Three sources say which patients are spoken for:
//!
//! - each model card's `training.data` (the cohort the U-Net was trained on:
//!   `family`, and `case_seeds` or `cohort_seed` + `cases`);
//! - the cohort registry, `docs/evaluation/cohorts.json`: every named cohort
//!   with its purpose (`training`, `tuning`, `evaluation`, `tests`);
//! - the cohort under evaluation: `truth.json` of each case (`seed`,
//!   `config.family`).
//!
//! [`check_cohort`] refuses a cohort that shares a patient with a model's
//! training set (always), with a registered tuning cohort (when evaluating),
//! or with a registered evaluation cohort (when tuning).

use super::EvaluationError;
use crate::phantom::cohort_case_seed;
use crate::segmentation::card::ModelCard;
use serde::{Deserialize, Serialize};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// Family of phantoms written before the generator had families.
pub const DEFAULT_FAMILY: &str = "basic";

/// Default location of the cohort registry, relative to the repository root.
pub const DEFAULT_REGISTRY: &str = "docs/evaluation/cohorts.json";

/// Most patients a card or registry entry may derive from `cohort_seed` +
/// `cases` (a guard against a typo asking for billions of seeds).
const MAX_DERIVED_CASES: u64 = 100_000;

/// One phantom patient: generator family and per-case seed.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct Patient {
    /// Generator family (`basic`, `clinical`).
    pub family: String,
    /// The per-case seed (`truth.json` `seed`).
    pub seed: u64,
}

/// Why an evaluation run may be using the cohort it was given.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Purpose {
    /// Figures to report: the cohort must be disjoint from training and tuning.
    #[default]
    Evaluation,
    /// Choosing parameters: the cohort must be disjoint from training and evaluation.
    Tuning,
}

impl Purpose {
    /// Lower-case name, as written in tables and the registry.
    pub fn name(self) -> &'static str {
        match self {
            Purpose::Evaluation => "evaluation",
            Purpose::Tuning => "tuning",
        }
    }
}

/// What a registered cohort is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RegisteredPurpose {
    /// U-Net training data (also listed on the model cards).
    Training,
    /// Parameter choices were made on it.
    Tuning,
    /// Reported figures come from it.
    Evaluation,
    /// The committed test suite's cases.
    Tests,
}

/// A named cohort of the registry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegisteredCohort {
    /// Name used in docs and tables.
    pub name: String,
    /// What it is for.
    pub purpose: RegisteredPurpose,
    /// Generator family.
    #[serde(default = "default_family")]
    pub family: String,
    /// `phantom cohort --seed`.
    pub base_seed: u64,
    /// `phantom cohort --count`.
    pub count: u64,
    /// What it was used for, in words.
    #[serde(default)]
    pub note: String,
}

impl RegisteredCohort {
    /// The cohort's patients (`cohort_case_seed(base_seed, 0..count)`).
    pub fn patients(&self) -> Result<BTreeSet<Patient>, String> {
        derive_patients(&self.family, self.base_seed, self.count)
    }
}

/// The registry file: every cohort this repository has used, with its purpose.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CohortRegistry {
    /// The cohorts.
    pub cohorts: Vec<RegisteredCohort>,
}

impl CohortRegistry {
    /// Reads and checks a registry file (names unique, seeds derivable).
    ///
    /// # Errors
    /// [`EvaluationError::Cohort`] naming the registry file and what is wrong.
    pub fn read(path: &Path) -> Result<Self, EvaluationError> {
        let bad = |reason: String| EvaluationError::Cohort {
            dir: path.to_path_buf(),
            reason,
        };
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        let registry: CohortRegistry =
            serde_json::from_str(&text).map_err(|e| bad(format!("cohort registry: {e}")))?;
        let mut names = BTreeSet::new();
        for c in &registry.cohorts {
            if !names.insert(c.name.as_str()) {
                return Err(bad(format!("cohort {:?} is registered twice", c.name)));
            }
            c.patients()
                .map_err(|e| bad(format!("cohort {:?}: {e}", c.name)))?;
        }
        Ok(registry)
    }

    /// The registered cohort whose patients are exactly `patients`, if any.
    pub fn find(&self, patients: &BTreeSet<Patient>) -> Option<&RegisteredCohort> {
        self.cohorts
            .iter()
            .find(|c| c.patients().is_ok_and(|p| &p == patients))
    }
}

fn default_family() -> String {
    DEFAULT_FAMILY.to_string()
}

fn derive_patients(family: &str, base_seed: u64, count: u64) -> Result<BTreeSet<Patient>, String> {
    if count > MAX_DERIVED_CASES {
        return Err(format!("{count} cases, more than {MAX_DERIVED_CASES}"));
    }
    Ok((0..count)
        .map(|i| Patient {
            family: family.to_string(),
            seed: cohort_case_seed(base_seed, i),
        })
        .collect())
}

/// The patients a model was trained on, from its card.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainingSet {
    /// The model's name (card `name`).
    pub model: String,
    /// Its training patients; empty when the card names no phantom training
    /// data (a model trained elsewhere cannot have seen a phantom).
    pub patients: BTreeSet<Patient>,
}

impl TrainingSet {
    /// Reads `training.data` of a card — one cohort object or an array of
    /// them: `family` (default `basic`), then `case_seeds` when listed, else
    /// `cohort_seed` + `cases`.
    ///
    /// # Errors
    /// A `training.data` that is present but malformed (the message names the
    /// field), so a typo cannot silently switch the check off.
    pub fn from_card(card: &ModelCard) -> Result<Self, String> {
        let model = card.name.clone();
        let Some(data) = card.details.get("training").and_then(|t| t.get("data")) else {
            return Ok(TrainingSet {
                model,
                patients: BTreeSet::new(),
            });
        };
        // one cohort, or a list of them (training mixes families)
        let patients = match data.as_array() {
            Some(sets) => {
                let mut all = BTreeSet::new();
                for (i, set) in sets.iter().enumerate() {
                    all.extend(patients_of_set(
                        &format!("{model}: training.data[{i}]"),
                        set,
                    )?);
                }
                all
            }
            None => patients_of_set(&format!("{model}: training.data"), data)?,
        };
        Ok(TrainingSet { model, patients })
    }
}

/// The patients of one `training.data` cohort object; `what` prefixes errors.
fn patients_of_set(what: &str, data: &serde_json::Value) -> Result<BTreeSet<Patient>, String> {
    let family = match data.get("family") {
        None => DEFAULT_FAMILY.to_string(),
        Some(f) => f
            .as_str()
            .ok_or_else(|| format!("{what}.family must be a string"))?
            .to_string(),
    };
    if let Some(seeds) = data.get("case_seeds") {
        let seeds = seeds
            .as_array()
            .ok_or_else(|| format!("{what}.case_seeds must be an array of seeds"))?;
        seeds
            .iter()
            .map(|s| {
                s.as_u64()
                    .map(|seed| Patient {
                        family: family.clone(),
                        seed,
                    })
                    .ok_or_else(|| format!("{what}.case_seeds holds {s}, not a seed"))
            })
            .collect()
    } else {
        let field = |name: &str| {
            data.get(name).and_then(|v| v.as_u64()).ok_or_else(|| {
                format!(
                    "{what} needs case_seeds, or cohort_seed and cases (missing or not a whole \
                     number: {name})"
                )
            })
        };
        derive_patients(&family, field("cohort_seed")?, field("cases")?)
            .map_err(|e| format!("{what}: {e}"))
    }
}

/// A case of the cohort under evaluation, as its truth file names it.
#[derive(Debug, Clone, PartialEq)]
pub struct CasePatient {
    /// Case folder name.
    pub case: String,
    /// Family and seed from its `truth.json`.
    pub patient: Patient,
}

#[derive(Deserialize)]
struct TruthIdentity {
    seed: u64,
    #[serde(default)]
    config: TruthConfigIdentity,
}

#[derive(Deserialize, Default)]
struct TruthConfigIdentity {
    #[serde(default = "default_family")]
    family: String,
}

/// Family and seed of a phantom case from its `truth.json`.
///
/// # Errors
/// [`EvaluationError::Cohort`] when the file is unreadable or has no seed.
pub fn read_case_patient(case: &str, truth_path: &Path) -> Result<CasePatient, EvaluationError> {
    let bad = |reason: String| EvaluationError::Cohort {
        dir: truth_path.to_path_buf(),
        reason,
    };
    let text = std::fs::read_to_string(truth_path).map_err(|e| bad(e.to_string()))?;
    let id: TruthIdentity =
        serde_json::from_str(&text).map_err(|e| bad(format!("truth.json: {e}")))?;
    Ok(CasePatient {
        case: case.to_string(),
        patient: Patient {
            family: id.config.family,
            seed: id.seed,
        },
    })
}

/// Checks that `cases` may be used for `purpose`: no patient of a model's
/// training set, and none of a registered cohort of the opposite purpose
/// (tuning when evaluating, evaluation when tuning).
///
/// # Errors
/// [`EvaluationError::Leak`] listing the shared cases and where they are spoken for.
pub fn check_cohort(
    cohort: &Path,
    cases: &[CasePatient],
    training: &[TrainingSet],
    registry: &CohortRegistry,
    purpose: Purpose,
) -> Result<(), EvaluationError> {
    let cohort_patients: BTreeSet<Patient> = cases.iter().map(|c| c.patient.clone()).collect();
    let mut conflicts: Vec<(String, &BTreeSet<Patient>)> = training
        .iter()
        .map(|t| {
            (
                format!("the training set of model {}", t.model),
                &t.patients,
            )
        })
        .collect();
    // the cohort itself may be registered with this very purpose; only the
    // opposite purpose (and training) are off limits
    let forbidden = match purpose {
        Purpose::Evaluation => RegisteredPurpose::Tuning,
        Purpose::Tuning => RegisteredPurpose::Evaluation,
    };
    let registered: Vec<(String, BTreeSet<Patient>)> = registry
        .cohorts
        .iter()
        .filter(|c| c.purpose == forbidden || c.purpose == RegisteredPurpose::Training)
        .filter_map(|c| {
            c.patients().ok().map(|p| {
                (
                    format!(
                        "registered {} cohort {:?}",
                        match c.purpose {
                            RegisteredPurpose::Training => "training",
                            RegisteredPurpose::Tuning => "tuning",
                            RegisteredPurpose::Evaluation => "evaluation",
                            RegisteredPurpose::Tests => "tests",
                        },
                        c.name
                    ),
                    p,
                )
            })
        })
        .collect();
    conflicts.extend(registered.iter().map(|(n, p)| (n.clone(), p)));
    let mut problems = Vec::new();
    for (source, patients) in conflicts {
        if patients.is_disjoint(&cohort_patients) {
            continue;
        }
        let shared: Vec<&CasePatient> = cases
            .iter()
            .filter(|c| patients.contains(&c.patient))
            .collect();
        let listed: Vec<String> = shared
            .iter()
            .take(5)
            .map(|c| format!("{} ({} seed {})", c.case, c.patient.family, c.patient.seed))
            .collect();
        problems.push(format!(
            "{} of its cases are patients of {source}: {}{}",
            shared.len(),
            listed.join(", "),
            if shared.len() > listed.len() {
                ", …"
            } else {
                ""
            }
        ));
    }
    if problems.is_empty() {
        return Ok(());
    }
    Err(EvaluationError::Leak {
        dir: cohort.to_path_buf(),
        purpose: purpose.name(),
        reason: problems.join("; "),
    })
}

/// Where the registry is looked for when `--cohort-registry` is not given:
/// [`DEFAULT_REGISTRY`] under the working directory, if it exists.
pub fn default_registry_path() -> Option<PathBuf> {
    let p = PathBuf::from(DEFAULT_REGISTRY);
    p.is_file().then_some(p)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn card(training: serde_json::Value) -> ModelCard {
        let text = serde_json::json!({
            "name": "m", "version": "1", "file": "m.onnx", "sha256": "00",
            "input_size": [8, 8], "input_spacing": [1.0, 1.0],
            "normalisation": {"kind": "lv_peak"}, "classes": ["background", "lv"],
            "training": training,
        })
        .to_string();
        serde_json::from_str(&text).unwrap()
    }

    fn case(name: &str, family: &str, seed: u64) -> CasePatient {
        CasePatient {
            case: name.into(),
            patient: Patient {
                family: family.into(),
                seed,
            },
        }
    }

    #[test]
    fn training_set_is_derived_from_cohort_seed_and_count_like_phantom_cohort() {
        let t = TrainingSet::from_card(&card(
            serde_json::json!({"data": {"cohort_seed": 1, "cases": 3}}),
        ))
        .unwrap();
        let expected: BTreeSet<Patient> = (0..3)
            .map(|i| Patient {
                family: "basic".into(),
                seed: cohort_case_seed(1, i),
            })
            .collect();
        assert_eq!(t.patients, expected);
    }

    #[test]
    fn explicit_case_seeds_and_family_win() {
        let t = TrainingSet::from_card(&card(serde_json::json!({"data": {
            "family": "clinical", "case_seeds": [5, 9], "cohort_seed": 1, "cases": 20}})))
        .unwrap();
        assert_eq!(t.patients.len(), 2);
        assert!(t.patients.iter().all(|p| p.family == "clinical"));
    }

    #[test]
    fn a_list_of_training_cohorts_unions_their_patients_per_family() {
        let t = TrainingSet::from_card(&card(serde_json::json!({"data": [
            {"family": "basic", "case_seeds": [5, 9]},
            {"family": "clinical", "case_seeds": [5]},
            {"family": "clinical", "cohort_seed": 6, "cases": 2},
        ]})))
        .unwrap();
        let basic = t.patients.iter().filter(|p| p.family == "basic").count();
        let clinical: Vec<u64> = t
            .patients
            .iter()
            .filter(|p| p.family == "clinical")
            .map(|p| p.seed)
            .collect();
        assert_eq!(basic, 2);
        assert_eq!(clinical.len(), 3);
        assert!(clinical.contains(&5) && clinical.contains(&cohort_case_seed(6, 1)));
        // one bad entry spoils the whole list, naming its index
        let err = TrainingSet::from_card(&card(serde_json::json!({"data": [
            {"case_seeds": [1]}, {"family": "clinical"}]})))
        .unwrap_err();
        assert!(err.contains("training.data[1]"), "{err}");
    }

    #[test]
    fn malformed_training_data_is_an_error_not_an_empty_set() {
        for bad in [
            serde_json::json!({"data": {"cohort_seed": 1}}),
            serde_json::json!({"data": {"case_seeds": "1,2"}}),
            serde_json::json!({"data": {"case_seeds": [1, -2]}}),
            serde_json::json!({"data": {"family": 3, "case_seeds": [1]}}),
        ] {
            assert!(TrainingSet::from_card(&card(bad.clone())).is_err(), "{bad}");
        }
        // no training data at all: a model trained elsewhere, nothing to leak
        let t = TrainingSet::from_card(&card(serde_json::json!({"seed": 7}))).unwrap();
        assert!(t.patients.is_empty());
    }

    #[test]
    fn a_cohort_with_a_training_patient_is_refused_and_the_case_named() {
        let training = [TrainingSet {
            model: "cta".into(),
            patients: [Patient {
                family: "basic".into(),
                seed: 42,
            }]
            .into(),
        }];
        let cases = [case("case_000", "basic", 41), case("case_001", "basic", 42)];
        let err = check_cohort(
            Path::new("/c"),
            &cases,
            &training,
            &CohortRegistry::default(),
            Purpose::Evaluation,
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("case_001") && err.contains("model cta"),
            "{err}"
        );
        assert!(!err.contains("case_000"), "{err}");
        // the same seed of another family is another patient
        let other = [case("case_001", "clinical", 42)];
        check_cohort(
            Path::new("/c"),
            &other,
            &training,
            &CohortRegistry::default(),
            Purpose::Evaluation,
        )
        .unwrap();
    }

    #[test]
    fn tuning_and_evaluation_cohorts_exclude_each_other() {
        let registry = CohortRegistry {
            cohorts: vec![
                RegisteredCohort {
                    name: "tune".into(),
                    purpose: RegisteredPurpose::Tuning,
                    family: "basic".into(),
                    base_seed: 3,
                    count: 4,
                    note: String::new(),
                },
                RegisteredCohort {
                    name: "eval".into(),
                    purpose: RegisteredPurpose::Evaluation,
                    family: "basic".into(),
                    base_seed: 9,
                    count: 4,
                    note: String::new(),
                },
            ],
        };
        let of = |base: u64| -> Vec<CasePatient> {
            (0..4)
                .map(|i| case(&format!("case_{i:03}"), "basic", cohort_case_seed(base, i)))
                .collect()
        };
        let check =
            |base, purpose| check_cohort(Path::new("/c"), &of(base), &[], &registry, purpose);
        // each cohort for its own purpose: fine
        check(3, Purpose::Tuning).unwrap();
        check(9, Purpose::Evaluation).unwrap();
        // the other way round: refused, naming the registered cohort
        let err = check(3, Purpose::Evaluation).unwrap_err().to_string();
        assert!(err.contains("tuning cohort \"tune\""), "{err}");
        let err = check(9, Purpose::Tuning).unwrap_err().to_string();
        assert!(err.contains("evaluation cohort \"eval\""), "{err}");
        // registry lookup by patients
        let patients: BTreeSet<Patient> = of(9).into_iter().map(|c| c.patient).collect();
        assert_eq!(
            registry.find(&patients).map(|c| c.name.as_str()),
            Some("eval")
        );
    }

    #[test]
    fn case_identity_reads_seed_and_family_with_basic_as_the_default() {
        let dir = tempfile::tempdir().unwrap();
        let old = dir.path().join("old.json");
        std::fs::write(&old, r#"{"seed": 12, "config": {"preset": "small"}}"#).unwrap();
        let new = dir.path().join("new.json");
        std::fs::write(&new, r#"{"seed": 13, "config": {"family": "clinical"}}"#).unwrap();
        assert_eq!(
            read_case_patient("a", &old).unwrap().patient.family,
            "basic"
        );
        let c = read_case_patient("b", &new).unwrap();
        assert_eq!(
            (c.patient.family.as_str(), c.patient.seed),
            ("clinical", 13)
        );
        std::fs::write(&new, r#"{"config": {}}"#).unwrap();
        assert!(read_case_patient("b", &new).is_err());
    }

    #[test]
    fn the_committed_registry_reads_and_the_cards_name_their_training_patients() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let registry = CohortRegistry::read(&root.join(DEFAULT_REGISTRY)).unwrap();
        for stem in ["cta_unet", "spect_unet"] {
            let path = root.join("models").join(format!("{stem}.json"));
            let card = ModelCard::parse(&std::fs::read_to_string(&path).unwrap(), &path).unwrap();
            let training = TrainingSet::from_card(&card).unwrap();
            assert!(
                !training.patients.is_empty(),
                "{stem} names no training patients"
            );
            // per family, the registry holds a training cohort that is exactly
            // the cards' training patients of that family
            let families: BTreeSet<&str> = training
                .patients
                .iter()
                .map(|p| p.family.as_str())
                .collect();
            assert_eq!(families.len(), 2, "{stem}: trained on both families");
            for family in families {
                let of_family: BTreeSet<Patient> = training
                    .patients
                    .iter()
                    .filter(|p| p.family == family)
                    .cloned()
                    .collect();
                let registered = registry
                    .find(&of_family)
                    .unwrap_or_else(|| panic!("{stem}'s {family} training set is not registered"));
                assert_eq!(registered.purpose, RegisteredPurpose::Training);
            }
        }
    }
}
