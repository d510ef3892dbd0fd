//! Per-step cost of a bundle's module called directly from Rust on one thread (no gRPC, no pool),
//! as StopCheck calls it on 200-step episodes: `score_last` on the growing prefix (or its last
//! `window` steps), or for a streaming module `score_step` on its window with the carried state.
//! Besides the quantiles over all steps it prints the median of the first ten steps against the
//! last ten, so a cost that grows with the prefix shows.
//!
//!   cargo run --release --example module_bench -- BUNDLE_DIR [EPISODES] [profiling:0|1] [window]

use std::time::Instant;

use policystop_server::bundle::load_bundle;
use policystop_server::scoring::Batch;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::PathBuf::from(&args[1]);
    let episodes: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(5);
    if let Some(p) = args.get(3) {
        tch::jit::set_profiling_mode(p == "1");
    }
    let window: usize = args.get(4).map(|s| s.parse()).transpose()?.unwrap_or(0);
    tch::set_num_threads(1);
    let _g = tch::no_grad_guard();
    let d = load_bundle("b", &dir, policystop_server::device::ComputeDevice::Cpu)?;
    // rows as the module reads them: the observation, then its sensor readings, and the action,
    // then its plan, where the bundle declares them
    let (od, ad, h) = (d.manifest.obs_width(), d.manifest.act_width(), d.manifest.max_horizon);
    let mut samples = Vec::new();
    let (mut early, mut late) = (Vec::new(), Vec::new());
    let mut first = Vec::new();
    let mut x = 1u32;
    let mut rnd = move || {
        x ^= x << 13;
        x ^= x >> 17;
        x ^= x << 5;
        (x as f32 / u32::MAX as f32) * 2.0 - 1.0
    };
    for e in 0..episodes + 1 {
        let obs: Vec<f32> = (0..h * od).map(|_| rnd()).collect();
        let act: Vec<f32> = (0..h * ad).map(|_| rnd()).collect();
        let mut state = d.module.stream().map_or_else(Vec::new, |spec| vec![0.0; spec.state_size]);
        for t in 1..=h {
            let started = Instant::now();
            if let Some(spec) = d.module.stream() {
                let step = Batch::stream_step(&obs[..t * od], &act[..t * ad], (od, ad), spec.window, t, state);
                state = d.module.score_newest(&step)?.states;
            } else {
                let s = if window > 0 { t.saturating_sub(window) } else { 0 };
                let b = Batch::single(obs[s * od..t * od].to_vec(), act[s * ad..t * ad].to_vec(), t - s);
                std::hint::black_box(d.module.score_last(&b)?);
            }
            let us = started.elapsed().as_secs_f64() * 1e6;
            if e > 0 {
                samples.push(us);
                if t <= 10 {
                    early.push(us)
                } else if t > h - 10 {
                    late.push(us)
                }
            } else {
                first.push(us)
            }
        }
    }
    first.sort_by(|a, b| a.partial_cmp(b).unwrap());
    println!("first episode: p50 {:.0} us, mean {:.0} us", first[first.len() / 2], first.iter().sum::<f64>() / first.len() as f64);
    samples.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let q = |p: f64| samples[((samples.len() - 1) as f64 * p) as usize];
    println!("{} p50 {:.0} us  p90 {:.0}  p99 {:.0}  min {:.0}", dir.display(), q(0.5), q(0.9), q(0.99), samples[0]);
    let median = |v: &mut Vec<f64>| {
        v.sort_by(|a, b| a.partial_cmp(b).unwrap());
        v[v.len() / 2]
    };
    if !early.is_empty() && !late.is_empty() {
        let (at_start, at_end) = (median(&mut early), median(&mut late));
        println!("steps 1-10 p50 {:.0} us, steps {}-{} p50 {:.0} us ({:.2}x)", at_start, h - 9, h, at_end, at_end / at_start);
    }
    Ok(())
}
