//! The scoring-module contract (docs/bundle-format.md) as the server calls it: the batch layout,
//! the optional streaming extensions, the three entry points and the warm-up checks a module must
//! pass before it serves. Calls here are synchronous libtorch work; the inference pool decides
//! where they run.

use tch::{Kind, Tensor};

use crate::error::InferenceError;

/// A batch in the module contract's layout: `obs [B,T,Do]`, `act [B,T,Da]` row-major (`Do` the
/// module's obs width: the observation, then its sensor readings where the bundle declares
/// sensors; `Da` its act width: the action, then its plan where the bundle declares one), zero
/// padded past each episode's length. For a streaming module's `score_step`, each row is the
/// last W steps of a prefix (zero padded before step 0), `lengths` the prefix lengths and
/// `state` the states after the previous steps `[B,S]`; `state` is empty otherwise.
#[derive(Debug, Clone)]
pub struct Batch {
    pub obs: Vec<f32>,
    pub act: Vec<f32>,
    pub lengths: Vec<i64>,
    pub steps: usize,
    pub state: Vec<f32>,
}

impl Batch {
    /// One episode of `steps` steps, unpadded.
    pub fn single(obs: Vec<f32>, act: Vec<f32>, steps: usize) -> Self {
        Batch { obs, act, lengths: vec![steps as i64], steps, state: Vec::new() }
    }

    /// One `score_step` row for a prefix of `prefix` steps: its last `window` steps, zero padded
    /// before step 0, taken from `obs`/`act`, which end with the prefix's newest step and hold at
    /// least min(prefix, window) steps; with the state after the step before.
    pub fn stream_step(obs: &[f32], act: &[f32], dims: (usize, usize), window: usize, prefix: usize, state: Vec<f32>) -> Self {
        let kept = prefix.min(window);
        let padded = |values: &[f32], dim: usize| {
            let mut row = vec![0.0; (window - kept) * dim];
            row.extend_from_slice(&values[values.len() - kept * dim..]);
            row
        };
        Batch { obs: padded(obs, dims.0), act: padded(act, dims.1), lengths: vec![prefix as i64], steps: window, state }
    }

    pub fn size(&self) -> usize {
        self.lengths.len()
    }

    /// Stacks single episodes of (possibly) different lengths into one zero-padded batch.
    pub fn stack(parts: &[&Batch], obs_width: usize, act_width: usize) -> Batch {
        let steps = parts.iter().map(|p| p.steps).max().unwrap_or(0);
        let rows: usize = parts.iter().map(|p| p.size()).sum();
        let mut obs = vec![0.0; rows * steps * obs_width];
        let mut act = vec![0.0; rows * steps * act_width];
        let mut lengths = Vec::with_capacity(rows);
        let mut state = Vec::new();
        let mut row = 0;
        for part in parts {
            for b in 0..part.size() {
                let (o, a) = (part.steps * obs_width, part.steps * act_width);
                obs[row * steps * obs_width..][..o].copy_from_slice(&part.obs[b * o..][..o]);
                act[row * steps * act_width..][..a].copy_from_slice(&part.act[b * a..][..a]);
                lengths.push(part.lengths[b]);
                row += 1;
            }
            state.extend_from_slice(&part.state);
        }
        Batch { obs, act, lengths, steps, state }
    }
}

/// Most floats of stream state a module may declare: every open session holds one (64 KiB, the
/// per-session memory budget), so a corrupt bundle cannot make sessions huge.
pub const MAX_STREAM_STATE: usize = 16 * 1024;

/// What a streaming module declares with `stream_spec()` (docs/bundle-format.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamSpec {
    /// Trailing steps one `score_step` reads.
    pub window: usize,
    /// Floats of state carried from one step to the next.
    pub state_size: usize,
}

/// The raw scores of a StopCheck call `[B]` and, for a streaming module, the states after
/// them `[B*S]` (empty otherwise).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Scored {
    pub scores: Vec<f32>,
    pub states: Vec<f32>,
}

/// A TorchScript detector module with its input sizes.
pub struct ScoringModule {
    module: tch::CModule,
    /// Values per row of `obs`: the manifest's `obs_width()`.
    obs_width: usize,
    /// Values per row of `act`: the manifest's `act_width()`.
    act_width: usize,
    receptive_field: Option<usize>,
    stream: Option<StreamSpec>,
    /// An optional method that returned something unusable; warm-up refuses the bundle.
    bad_extension: Option<String>,
    /// Where the module's parameters live; inputs are copied there per call.
    device: tch::Device,
}

impl ScoringModule {
    /// Wraps a loaded module; reads its optional streaming extensions (docs/bundle-format.md):
    /// `receptive_field()`, how many trailing steps `score_last` needs, or `stream_spec()`, the
    /// window and state size of `score_step`.
    pub fn new(module: tch::CModule, obs_width: usize, act_width: usize) -> Self {
        use tch::IValue::{Int, Tuple};
        let mut bad_extension = None;
        // no such method: bundles without the extension
        let receptive_field = match module.method_is::<tch::IValue>("receptive_field", &[]) {
            Err(_) => None,
            Ok(Int(w)) if w >= 1 => Some(w as usize),
            Ok(other) => {
                bad_extension = Some(format!("receptive_field() returned {other:?}: expected an int >= 1"));
                None
            }
        };
        let stream = match module.method_is::<tch::IValue>("stream_spec", &[]) {
            Err(_) => None,
            Ok(value) => {
                let spec = match &value {
                    Tuple(spec) => match spec[..] {
                        [Int(w), Int(s)] if w >= 1 && s >= 1 && s as usize <= MAX_STREAM_STATE => {
                            Some(StreamSpec { window: w as usize, state_size: s as usize })
                        }
                        _ => None,
                    },
                    _ => None,
                };
                if spec.is_none() {
                    bad_extension =
                        Some(format!("stream_spec() returned {value:?}: expected (window >= 1, 1 <= state size <= {MAX_STREAM_STATE})"));
                }
                spec
            }
        };
        if receptive_field.is_some() && stream.is_some() {
            bad_extension = Some("the module declares both receptive_field() and stream_spec(): one or the other".into());
        }
        ScoringModule { module, obs_width, act_width, receptive_field, stream, bad_extension, device: tch::Device::Cpu }
    }

    /// Declares the device the module was loaded onto (`CModule::load_data_on_device`).
    pub fn on_device(self, device: tch::Device) -> Self {
        ScoringModule { device, ..self }
    }

    /// A module that must never be called, with these input widths: for tests of the logic that
    /// only reads a detector's manifest and declared extensions.
    #[cfg(test)]
    pub fn never_called(obs_width: usize, act_width: usize) -> Self {
        let x = Tensor::zeros([1], (Kind::Float, tch::Device::Cpu));
        let module = tch::CModule::create_by_tracing("unused", "forward", &[x], &mut |xs| vec![xs[0].shallow_clone()])
            .expect("tracing a trivial module");
        ScoringModule::new(module, obs_width, act_width)
    }

    /// Declares a stream as if the module had `stream_spec()`: for tests of the session logic,
    /// which never call the module.
    #[cfg(test)]
    pub fn assume_stream(mut self, spec: StreamSpec) -> Self {
        self.stream = Some(spec);
        self
    }

    /// Trailing steps `score_last` needs (`None`: the whole prefix).
    pub fn receptive_field(&self) -> Option<usize> {
        self.receptive_field
    }

    /// How StopCheck streams this module through `score_step` (`None`: it uses `score_last`).
    pub fn stream(&self) -> Option<StreamSpec> {
        self.stream
    }

    /// Trailing steps a session must keep for its next call (`None`: the whole prefix).
    pub fn window(&self) -> Option<usize> {
        self.receptive_field.or(self.stream.map(|s| s.window))
    }

    pub fn obs_width(&self) -> usize {
        self.obs_width
    }

    pub fn act_width(&self) -> usize {
        self.act_width
    }

    fn inputs(&self, batch: &Batch) -> [Tensor; 3] {
        let (b, t) = (batch.size() as i64, batch.steps as i64);
        [
            Tensor::from_slice(&batch.obs).view([b, t, self.obs_width as i64]),
            Tensor::from_slice(&batch.act).view([b, t, self.act_width as i64]),
            Tensor::from_slice(&batch.lengths),
        ]
        .map(|x| x.to_device(self.device))
    }

    /// Raw score of the full prefix of each episode: `[B]`.
    pub fn score_last(&self, batch: &Batch) -> Result<Vec<f32>, InferenceError> {
        let out = self.module.method_ts("score_last", &self.inputs(batch))?;
        to_scores(out, "score_last", vec![batch.size() as i64])
    }

    /// Raw score of each batch row's newest prefix, as StopCheck needs it: `score_step` for a
    /// streaming module (with the next states), `score_last` otherwise.
    pub fn score_newest(&self, batch: &Batch) -> Result<Scored, InferenceError> {
        let Some(spec) = self.stream else {
            return Ok(Scored { scores: self.score_last(batch)?, states: Vec::new() });
        };
        let b = batch.size() as i64;
        if batch.steps != spec.window || batch.state.len() != batch.size() * spec.state_size {
            return Err(InferenceError::Shape {
                method: "score_step input",
                got: vec![b, batch.steps as i64, batch.state.len() as i64],
                expected: vec![b, spec.window as i64, b * spec.state_size as i64],
            });
        }
        let state = Tensor::from_slice(&batch.state).view([b, spec.state_size as i64]).to_device(self.device);
        let [obs, act, lengths] = self.inputs(batch);
        let inputs = [state, obs, act, lengths].map(tch::IValue::Tensor);
        match self.module.method_is("score_step", &inputs)? {
            tch::IValue::Tuple(out) => match <[tch::IValue; 2]>::try_from(out) {
                Ok([tch::IValue::Tensor(scores), tch::IValue::Tensor(states)]) => Ok(Scored {
                    scores: to_scores(scores, "score_step", vec![b])?,
                    states: to_scores(states, "score_step", vec![b, spec.state_size as i64])?,
                }),
                _ => Err(InferenceError::NotATuple("score_step")),
            },
            _ => Err(InferenceError::NotATuple("score_step")),
        }
    }

    /// Raw score of every prefix of each episode: `[B*T]`, row-major.
    pub fn score_all(&self, batch: &Batch) -> Result<Vec<f32>, InferenceError> {
        let out = self.module.forward_ts(&self.inputs(batch))?;
        to_scores(out, "forward", vec![batch.size() as i64, batch.steps as i64])
    }
}

fn to_scores(out: Tensor, method: &'static str, expected: Vec<i64>) -> Result<Vec<f32>, InferenceError> {
    if out.size() != expected {
        return Err(InferenceError::Shape { method, got: out.size(), expected });
    }
    let scores = Vec::<f32>::try_from(out.to_device(tch::Device::Cpu).to_kind(Kind::Float).contiguous().view(-1))?;
    Ok(scores)
}

/// Deterministic pseudo-random values in [-1, 1) for the warm-up checks.
fn pseudo_random(n: usize, seed: u64) -> Vec<f32> {
    let mut x = seed | 1;
    (0..n)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

fn agrees(expected: f32, got: f32) -> bool {
    expected.is_finite() && (expected - got).abs() <= 1e-5 * (1.0 + expected.abs())
}

/// Runs both entry points once on zeros at a short and at the full horizon, checking shapes and
/// that `score_last` agrees with the last column of `forward`. A module that declares a
/// streaming extension must keep its claim on deterministic pseudo-random input, or it is
/// refused: `receptive_field()` W, the same `score_last` on the last W steps as on the whole
/// prefix; `stream_spec()`, `score_step` carried over a whole episode gives `forward`'s scores.
pub fn warm_up(module: &ScoringModule, max_horizon: usize) -> Result<(), InferenceError> {
    let _no_grad = tch::no_grad_guard();
    if let Some(problem) = &module.bad_extension {
        return Err(InferenceError::BadExtension(problem.clone()));
    }
    let (od, ad) = (module.obs_width, module.act_width);
    let (obs, act) = (pseudo_random(max_horizon * od, 0x2545_F491_4F6C_DD1D), pseudo_random(max_horizon * ad, 0x9E37_79B9_7F4A_7C15));
    if let Some(window) = module.receptive_field.filter(|&w| w < max_horizon) {
        let full = module.score_last(&Batch::single(obs.clone(), act.clone(), max_horizon))?[0];
        let start = max_horizon - window;
        let windowed =
            module.score_last(&Batch::single(obs[start * od..].to_vec(), act[start * ad..].to_vec(), window))?[0];
        if !agrees(full, windowed) {
            return Err(InferenceError::WindowMismatch { window, horizon: max_horizon, full, windowed });
        }
    }
    if let Some(spec) = module.stream {
        if spec.window > max_horizon {
            return Err(InferenceError::BadExtension(format!(
                "stream_spec() declares a window of {} steps, longer than the horizon of {max_horizon}",
                spec.window
            )));
        }
        let expected = module.score_all(&Batch::single(obs.clone(), act.clone(), max_horizon))?;
        let mut state = vec![0.0; spec.state_size];
        for k in 1..=max_horizon {
            let step = Batch::stream_step(&obs[..k * od], &act[..k * ad], (od, ad), spec.window, k, state);
            let scored = module.score_newest(&step)?;
            if !agrees(expected[k - 1], scored.scores[0]) {
                return Err(InferenceError::StreamMismatch { step: k - 1, forward: expected[k - 1], streamed: scored.scores[0] });
            }
            state = scored.states;
        }
    }
    for steps in [1.min(max_horizon), max_horizon] {
        let batch = Batch::single(
            vec![0.0; steps * module.obs_width],
            vec![0.0; steps * module.act_width],
            steps,
        );
        let last = module.score_last(&batch)?;
        let all = module.score_all(&batch)?;
        if !last.iter().chain(all.iter()).all(|s| s.is_finite()) {
            return Err(InferenceError::NonFinite { method: "warm-up" });
        }
        let (a, b) = (last[0], all[steps - 1]);
        if (a - b).abs() > 1e-4 * (1.0 + a.abs().max(b.abs())) {
            return Err(InferenceError::Inconsistent { last: a, forward: b });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stacking_pads_each_episode_with_zeros_to_the_longest() {
        let a = Batch::single(vec![1.0, 2.0], vec![10.0], 1); // obs_dim 2, act_dim 1
        let b = Batch::single(vec![3.0, 4.0, 5.0, 6.0, 7.0, 8.0], vec![11.0, 12.0, 13.0], 3);
        let s = Batch::stack(&[&a, &b], 2, 1);
        assert_eq!((s.size(), s.steps), (2, 3));
        assert_eq!(s.lengths, vec![1, 3]);
        assert_eq!(s.obs, vec![1.0, 2.0, 0.0, 0.0, 0.0, 0.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]);
        assert_eq!(s.act, vec![10.0, 0.0, 0.0, 11.0, 12.0, 13.0]);
    }

    #[test]
    fn stacking_keeps_multi_row_parts_in_order() {
        let two = Batch { obs: vec![1.0, 2.0], act: vec![3.0, 4.0], lengths: vec![1, 1], steps: 1, state: Vec::new() };
        let one = Batch::single(vec![5.0, 6.0], vec![7.0, 8.0], 2);
        let s = Batch::stack(&[&two, &one], 1, 1);
        assert_eq!(s.lengths, vec![1, 1, 2]);
        assert_eq!(s.obs, vec![1.0, 0.0, 2.0, 0.0, 5.0, 6.0]);
        assert_eq!(s.act, vec![3.0, 0.0, 4.0, 0.0, 7.0, 8.0]);
        assert!(s.state.is_empty());
    }

    #[test]
    fn stacking_stream_steps_concatenates_their_states_in_row_order() {
        let a = Batch::stream_step(&[9.0, 1.0, 2.0], &[9.0, 3.0, 4.0], (1, 1), 2, 7, vec![0.5, 0.6]);
        let b = Batch::stream_step(&[6.0], &[8.0], (1, 1), 2, 1, vec![0.7, 0.8]);
        let s = Batch::stack(&[&a, &b], 1, 1);
        assert_eq!((s.steps, s.lengths.clone()), (2, vec![7, 1]));
        assert_eq!(s.obs, vec![1.0, 2.0, 0.0, 6.0], "the last W steps, zero padded before step 0");
        assert_eq!(s.act, vec![3.0, 4.0, 0.0, 8.0]);
        assert_eq!(s.state, vec![0.5, 0.6, 0.7, 0.8]);
    }
}
