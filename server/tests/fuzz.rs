//! Property-based fuzzing (proptest) of request validation and the session state machine, the
//! manifest parser, the configuration parser and the bearer-token check.
//!
//! CI runs CI_CASES cases per property (a few seconds); PROPTEST_CASES overrides it. A long run:
//! `PROPTEST_CASES=200000 cargo test --release -p policystop-server --test fuzz` (README).
//!
//! Properties: nothing panics; a step is rejected exactly when the documented checks say so, in
//! their documented order, and a rejection changes nothing; the expected index advances by one on
//! each accepted step and never otherwise; every buffer handed to the module is bounded by
//! `max_steps x dims` and matches its declared length (a plan, and sensor readings, stored exactly
//! when the detector declares them); stop is sticky (the first reason and index never change); scores and
//! thresholds follow the aggregation and the calibration.

use std::path::Path;
use std::sync::Arc;

use policystop_server::auth::AuthToken;
use policystop_server::bundle::{Aggregation, Calibration, Detector, Manifest};
use policystop_server::config::Config;
use policystop_server::episode::{Step, StopReason};
use policystop_server::error::InferenceError;
use policystop_server::scoring::ScoringModule;
use policystop_server::session::Session;
use proptest::prelude::*;

const OBS_DIM: usize = 3;
const ACT_DIM: usize = 2;

/// A detector whose module is never called: a session only reads its manifest.
fn detector(aggregation: Aggregation, thresholds: Vec<f32>, plan_steps: usize, sensors: usize) -> Arc<Detector> {
    let x = tch::Tensor::zeros([1], (tch::Kind::Float, tch::Device::Cpu));
    let module = tch::CModule::create_by_tracing("unused", "forward", &[x], &mut |xs| vec![xs[0].shallow_clone()])
        .expect("tracing a trivial module");
    Arc::new(Detector {
        name: "fuzz".into(),
        manifest: Manifest {
            schema_version: 1,
            kind: "fuzz".into(),
            obs_dim: OBS_DIM,
            act_dim: ACT_DIM,
            max_horizon: thresholds.len(),
            aggregation,
            module_file: "module.pt".into(),
            module_sha256: "0".repeat(64),
            torch_version: "2.13.0".into(),
            calibration: Some(Calibration {
                method: "fuzz".into(),
                alpha: 0.1,
                n_episodes: 10,
                source: "fuzz".into(),
                thresholds,
                n_conformal: Some(10),
            }),
            plan_steps,
            sensors: (0..sensors).map(|i| format!("sensor_{i}")).collect(),
        },
        module: Arc::new(ScoringModule::new(module, OBS_DIM + sensors, ACT_DIM * (1 + plan_steps))),
    })
}

/// Values a client may send: ordinary, huge, tiny, signed zeros, NaN, infinities.
fn value() -> impl Strategy<Value = f32> {
    prop_oneof![
        6 => -10.0f32..10.0,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(f32::NEG_INFINITY),
        1 => Just(f32::MAX),
        1 => Just(-f32::MAX),
        1 => Just(f32::MIN_POSITIVE),
        1 => Just(-0.0f32),
        1 => any::<f32>(),
    ]
}

/// Mostly valid vectors, so that sequences get deep into an episode; else special values, wrong
/// lengths, a huge one.
fn vector(dim: usize) -> impl Strategy<Value = Vec<f32>> {
    prop_oneof![
        12 => prop::collection::vec(-1e6f32..1e6, dim),
        3 => prop::collection::vec(value(), dim),
        2 => prop::collection::vec(value(), 0..(3 * dim)),
        1 => prop::collection::vec(Just(1.0f32), 10_000),
    ]
}

#[derive(Debug, Clone)]
enum IndexChoice {
    Expected,
    Offset(i64),
    Any(u32),
}

#[derive(Debug, Clone)]
enum Raw {
    Score(f32),
    Failed,
}

#[derive(Debug, Clone)]
struct Op {
    index: IndexChoice,
    observation: Vec<f32>,
    action: Vec<f32>,
    planned_actions: Vec<f32>,
    sensors: Vec<f32>,
    raw: Raw,
}

fn op() -> impl Strategy<Value = Op> {
    let index = prop_oneof![
        6 => Just(IndexChoice::Expected),
        2 => (-3i64..=3).prop_map(IndexChoice::Offset),
        1 => prop_oneof![Just(u32::MAX), Just(u32::MAX - 1), any::<u32>()].prop_map(IndexChoice::Any),
    ];
    let raw = prop_oneof![8 => value().prop_map(Raw::Score), 1 => Just(Raw::Failed)];
    let plan = prop_oneof![2 => vector(PLAN_STEPS * ACT_DIM), 1 => Just(Vec::new())];
    let sensors = prop_oneof![2 => vector(SENSORS), 1 => Just(Vec::new())];
    (index, vector(OBS_DIM), vector(ACT_DIM), plan, sensors, raw).prop_map(
        |(index, observation, action, planned_actions, sensors, raw)| Op { index, observation, action, planned_actions, sensors, raw },
    )
}

/// The plan a planning fuzz detector declares.
const PLAN_STEPS: usize = 2;
/// The sensor channels a sensing fuzz detector declares.
const SENSORS: usize = 3;

/// The documented checks, in their documented order (docs/server.md): index, horizon, then
/// field by field (observation, action) its length and its values, then the plan and then the
/// sensors where the detector declares them: present, its length, its values.
fn expected_rejection(step: &Step, expected: u32, max_steps: usize, plan_steps: usize, sensors: usize) -> Option<StopReason> {
    if step.index != expected {
        return Some(StopReason::StepOutOfOrder);
    }
    if expected as usize >= max_steps {
        return Some(StopReason::HorizonExceeded);
    }
    for (values, dim) in [(&step.observation, OBS_DIM), (&step.action, ACT_DIM)] {
        if values.len() != dim {
            return Some(StopReason::InvalidShape);
        }
        if !values.iter().all(|v| v.is_finite()) {
            return Some(StopReason::NonFiniteInput);
        }
    }
    for (values, dim) in [(&step.planned_actions, plan_steps * ACT_DIM), (&step.sensors, sensors)] {
        if dim == 0 {
            continue;
        }
        if values.is_empty() {
            return Some(StopReason::MissingInput);
        }
        if values.len() != dim {
            return Some(StopReason::InvalidShape);
        }
        if !values.iter().all(|v| v.is_finite()) {
            return Some(StopReason::NonFiniteInput);
        }
    }
    None
}

/// Sensor channel names: ordinary, repeated (few distinct short ones), empty, near and past the
/// 64-byte limit, anything.
fn sensor_name() -> impl Strategy<Value = String> {
    prop_oneof![
        4 => "[a-c]{1,2}",
        1 => Just(String::new()),
        1 => "x{63,66}",
        1 => any::<String>(),
    ]
}

/// `authorization` values near the right one: scheme case, separators, truncated or extended
/// tokens, arbitrary bytes.
fn header() -> impl Strategy<Value = Vec<u8>> {
    let crafted = (
        prop_oneof![Just("Bearer"), Just("bearer"), Just("BEARER"), Just("Basic"), Just(""), Just("Bearer:")],
        prop_oneof![Just(" "), Just("  "), Just("\t"), Just(""), Just(" \u{0}")],
        prop_oneof![
            Just(TOKEN.to_owned()),
            Just(TOKEN[..TOKEN.len() - 1].to_owned()),
            Just(format!("{TOKEN}x")),
            Just(TOKEN.to_uppercase()),
            Just(format!("{TOKEN} ")),
            "[ -~]{0,30}",
        ],
    )
        .prop_map(|(scheme, sep, token)| format!("{scheme}{sep}{token}").into_bytes());
    prop_oneof![2 => crafted, 1 => prop::collection::vec(any::<u8>(), 0..80)]
}

const TOKEN: &str = "fuzz-token-0123456789";

/// Cases per property when PROPTEST_CASES is not set.
const CI_CASES: u32 = 1024;

fn config() -> ProptestConfig {
    let mut config = ProptestConfig::default(); // reads PROPTEST_CASES
    if std::env::var_os("PROPTEST_CASES").is_none() {
        config.cases = CI_CASES;
    }
    config
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn session_state_machine(
        aggregation in prop_oneof![Just(Aggregation::Instantaneous), Just(Aggregation::RunningMax)],
        thresholds in prop::collection::vec(-5.0f32..5.0, 1..12),
        cap in prop_oneof![Just(usize::MAX), 1usize..14],
        score_every in prop_oneof![3 => Just(1usize), 1 => 2usize..4],
        score_phase in 0u64..4,
        plan_steps in prop_oneof![Just(0), Just(PLAN_STEPS)],
        sensors in prop_oneof![Just(0), Just(SENSORS)],
        ops in prop::collection::vec(op(), 0..64),
    ) {
        let horizon = thresholds.len();
        let mut session = Session::new(detector(aggregation, thresholds.clone(), plan_steps, sensors), cap).with_score_every(score_every, score_phase);
        let max_steps = cap.min(horizon);
        prop_assert_eq!(session.max_steps(), max_steps);

        let mut expected: u32 = 0;
        let mut aggregate: Option<f32> = None;
        let mut first_stop: Option<(Option<StopReason>, Option<u32>)> = None;
        for op in ops {
            let index = match op.index {
                IndexChoice::Expected => expected,
                IndexChoice::Offset(d) => (expected as i64 + d).clamp(0, u32::MAX as i64) as u32,
                IndexChoice::Any(i) => i,
            };
            let step = Step { index, observation: op.observation, action: op.action, planned_actions: op.planned_actions, sensors: op.sensors };
            let decision = match (session.check(&step), expected_rejection(&step, expected, max_steps, plan_steps, sensors)) {
                (Err(rejection), Some(reason)) => {
                    prop_assert_eq!(rejection.reason(), reason, "{:?}", rejection);
                    let d = session.reject(step.index, &rejection);
                    prop_assert!(!d.accepted && d.stop() && d.score.is_none() && !d.detail.is_empty());
                    prop_assert_eq!(session.expected_index(), expected, "a rejection changes nothing");
                    d
                }
                (Ok(()), None) => {
                    let d = match session.push(&step) {
                        Some(batch) => {
                            prop_assert!(batch.steps >= 1 && batch.steps <= expected as usize + 1);
                            prop_assert!(batch.steps <= max_steps, "buffer beyond max_steps");
                            prop_assert_eq!(batch.obs.len(), batch.steps * (OBS_DIM + sensors), "sensors are stored exactly when declared");
                            prop_assert_eq!(batch.act.len(), batch.steps * ACT_DIM * (1 + plan_steps), "the plan is stored exactly when declared");
                            prop_assert_eq!(&batch.lengths, &vec![batch.steps as i64]);
                            let raw = match op.raw {
                                Raw::Score(s) => Ok(s),
                                Raw::Failed => Err(InferenceError::Panicked),
                            };
                            let d = session.record(step.index, raw);
                            match op.raw {
                                Raw::Score(s) if s.is_finite() => {
                                    let folded = aggregation.fold(aggregate, s);
                                    aggregate = Some(folded);
                                    prop_assert_eq!(d.score, Some(folded));
                                }
                                _ => {
                                    prop_assert!(d.score.is_none() && d.stop());
                                }
                            }
                            d
                        }
                        None => {
                            prop_assert!(score_every > 1 && aggregate.is_some()
                                && !(step.index as u64 + score_phase).is_multiple_of(score_every as u64),
                                "only a score_every gap skips scoring");
                            let d = session.record_unscored(step.index);
                            prop_assert_eq!(d.score, aggregate);
                            d
                        }
                    };
                    prop_assert!(d.accepted);
                    expected += 1;
                    prop_assert_eq!(session.expected_index(), expected, "accepted steps advance by one");
                    prop_assert_eq!(d.threshold, thresholds[step.index as usize]);
                    if let Some(score) = d.score {
                        if score > d.threshold {
                            prop_assert!(d.stop());
                        }
                    }
                    d
                }
                (got, want) => {
                    prop_assert!(false, "check gave {:?}, the documented rules {:?}, for {:?}", got, want, step);
                    unreachable!()
                }
            };
            prop_assert_eq!(decision.index, step.index);
            match first_stop {
                None if decision.stop() => first_stop = Some((decision.reason(), decision.stop_index())),
                None => prop_assert_eq!(decision.reason(), None, "no reason while not stopped"),
                Some(first) => {
                    prop_assert!(decision.stop(), "stop is sticky");
                    prop_assert_eq!((decision.reason(), decision.stop_index()), first, "the first stop stays");
                }
            }
            prop_assert!(session.expected_index() as usize <= max_steps);
        }
    }

    #[test]
    fn manifest_parse_never_panics_on_text(text in any::<String>()) {
        let _ = Manifest::parse(&text, Path::new("fuzz.json"));
    }

    #[test]
    fn manifest_parse_validates_structured_input(
        schema in prop_oneof![Just(serde_json::json!(1)), any::<i64>().prop_map(|v| serde_json::json!(v))],
        obs_dim in prop_oneof![Just(serde_json::json!(3)), any::<i64>().prop_map(|v| serde_json::json!(v)), Just(serde_json::json!("3"))],
        act_dim in prop_oneof![Just(serde_json::json!(2)), any::<i64>().prop_map(|v| serde_json::json!(v)), Just(serde_json::json!(1e300))],
        horizon in prop_oneof![1u64..6, Just(0u64), Just(u64::MAX)],
        aggregation in prop_oneof![Just("running_max"), Just("instantaneous"), Just("mean"), Just("")],
        module_file in prop_oneof![Just("module.pt".to_owned()), Just("../escape.pt".to_owned()), Just(".hidden".to_owned()), Just("a/b".to_owned()), "[ -~]{0,12}"],
        sha in prop_oneof![Just("a".repeat(64)), "[0-9a-fA-Fg]{0,70}"],
        thresholds in prop_oneof![
            Just(None),
            prop::collection::vec(prop_oneof![Just(serde_json::json!(1.0)), Just(serde_json::json!(null)), Just(serde_json::json!("inf")), any::<f64>().prop_map(|v| serde_json::json!(v))], 0..7).prop_map(Some),
        ],
        alpha in prop_oneof![Just(0.1f64), any::<f64>()],
        plan_steps in prop_oneof![Just(None), (0u64..70).prop_map(|v| Some(serde_json::json!(v))), any::<i64>().prop_map(|v| Some(serde_json::json!(v)))],
        sensors in prop_oneof![
            1 => Just(None),
            3 => prop::collection::vec(sensor_name(), 0..5).prop_map(|names| Some(serde_json::json!(names))),
            2 => (0usize..40).prop_map(|n| Some(serde_json::json!((0..n).map(|i| format!("s{i}")).collect::<Vec<_>>()))),
            1 => prop_oneof![
                Just(serde_json::json!("force")),
                Just(serde_json::json!([1.0])),
                Just(serde_json::json!(null)),
                Just(serde_json::json!({"force": 1})),
            ].prop_map(Some),
        ],
    ) {
        let calibration = thresholds.map(|t| serde_json::json!({
            "method": "m", "alpha": alpha, "n_episodes": 3, "source": "s", "thresholds": t,
        }));
        let mut json = serde_json::json!({
            "schema_version": schema, "kind": "k", "obs_dim": obs_dim, "act_dim": act_dim,
            "max_horizon": horizon, "aggregation": aggregation, "module_file": module_file,
            "module_sha256": sha, "torch_version": "2.13.0", "calibration": calibration,
        });
        if let Some(h) = &plan_steps {
            json["plan_steps"] = h.clone();
        }
        if let Some(names) = &sensors {
            json["sensors"] = names.clone();
        }
        let text = json.to_string();
        if let Ok(m) = Manifest::parse(&text, Path::new("fuzz.json")) {
            prop_assert_eq!(m.schema_version, 1);
            prop_assert!(m.obs_dim >= 1 && m.act_dim >= 1 && m.max_horizon >= 1);
            prop_assert_eq!(Some(m.plan_steps as u64), plan_steps.map_or(Some(0), |h| h.as_u64()));
            prop_assert!(m.plan_steps <= 64 && m.act_dim.checked_mul(1 + m.plan_steps).is_some());
            let declared: Vec<String> = sensors.map_or_else(Vec::new, |names| serde_json::from_value(names).expect("a list of names"));
            prop_assert_eq!(&m.sensors, &declared);
            prop_assert!(m.sensors.len() <= 32 && m.obs_dim.checked_add(m.sensor_dim()).is_some());
            for (i, name) in m.sensors.iter().enumerate() {
                prop_assert!(!name.is_empty() && name.len() <= 64 && !m.sensors[..i].contains(name), "{:?}", m.sensors);
            }
            prop_assert!(!m.module_file.is_empty() && !m.module_file.contains(['/', '\\']) && !m.module_file.starts_with('.'));
            prop_assert!(m.module_sha256.len() == 64 && m.module_sha256.bytes().all(|b| b.is_ascii_hexdigit()));
            if let Some(c) = &m.calibration {
                prop_assert_eq!(c.thresholds.len(), m.max_horizon);
                prop_assert!(c.thresholds.iter().all(|t| t.is_finite()));
                prop_assert!(c.alpha > 0.0 && c.alpha < 1.0);
            }
        }
    }

    #[test]
    fn config_parse_never_panics(text in "(\\[[a-z]{0,10}\\]\n)?([a-z_]{1,20} = (\"[ -~]{0,10}\"|[0-9-]{1,22}|true)\n){0,6}") {
        let _ = Config::from_toml(&text, Path::new("fuzz.toml"));
    }

    #[test]
    fn bearer_check_accepts_exactly_the_token(header in header()) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("token");
        std::fs::write(&path, TOKEN).unwrap();
        let token = AuthToken::from_file(&path).unwrap();
        let ok = token.check(Some(&header)).is_ok();
        let text = String::from_utf8_lossy(&header);
        let exact = text.split_once(' ').is_some_and(|(scheme, rest)| {
            scheme.eq_ignore_ascii_case("bearer") && rest.trim_matches(|c: char| c.is_ascii_whitespace()) == TOKEN
        }) && std::str::from_utf8(&header).is_ok();
        prop_assert_eq!(ok, exact, "{:?}", text);
    }
}
