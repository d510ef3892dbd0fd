//! Server CPU time (utime + stime from /proc/<pid>/stat) and resident memory (VmRSS from
//! /proc/<pid>/status), sampled over a run.

use std::time::{Duration, Instant};

use anyhow::Context;
use serde_json::{json, Value};
use tokio::sync::oneshot;

/// Clock ticks per second of /proc/<pid>/stat times (USER_HZ; 100 on every Linux x86-64 kernel).
const USER_HZ: f64 = 100.0;

/// CPU seconds (user + system) the process has used so far.
pub fn cpu_seconds(pid: u32) -> anyhow::Result<f64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/stat")).with_context(|| format!("/proc/{pid}/stat"))?;
    // the command name in parentheses may hold spaces: fields are counted after the last ')'
    let rest = &text[text.rfind(')').context("malformed stat")? + 2..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    // after the name: state(3) ... utime is field 14 and stime field 15 of the whole line
    let utime: f64 = fields.get(11).context("utime")?.parse()?;
    let stime: f64 = fields.get(12).context("stime")?.parse()?;
    Ok((utime + stime) / USER_HZ)
}

/// VmRSS in KiB.
pub fn rss_kib(pid: u32) -> anyhow::Result<u64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).with_context(|| format!("/proc/{pid}/status"))?;
    let line = text.lines().find(|l| l.starts_with("VmRSS:")).context("no VmRSS")?;
    Ok(line.split_whitespace().nth(1).context("VmRSS value")?.parse()?)
}

/// Samples RSS every 100 ms until `finish`; reports CPU used and RSS at start, peak and end.
pub struct ProcSampler {
    pid: Option<u32>,
    started: Instant,
    cpu_start: f64,
    rss_start: u64,
    stop: Option<oneshot::Sender<()>>,
    task: Option<tokio::task::JoinHandle<u64>>,
}

impl ProcSampler {
    pub fn start(pid: Option<u32>) -> Self {
        let (cpu_start, rss_start) = match pid {
            Some(p) => (cpu_seconds(p).unwrap_or(0.0), rss_kib(p).unwrap_or(0)),
            None => (0.0, 0),
        };
        let (tx, mut rx) = oneshot::channel();
        let task = pid.map(|p| {
            tokio::spawn(async move {
                let mut peak = rss_start;
                loop {
                    peak = peak.max(rss_kib(p).unwrap_or(0));
                    tokio::select! {
                        _ = &mut rx => break,
                        _ = tokio::time::sleep(Duration::from_millis(100)) => {}
                    }
                }
                peak
            })
        });
        ProcSampler { pid, started: Instant::now(), cpu_start, rss_start, stop: Some(tx), task }
    }

    pub async fn finish(mut self) -> Value {
        let Some(pid) = self.pid else { return Value::Null };
        let elapsed = self.started.elapsed().as_secs_f64();
        let cpu = cpu_seconds(pid).unwrap_or(0.0) - self.cpu_start;
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        let peak = match self.task.take() {
            Some(t) => t.await.unwrap_or(0),
            None => 0,
        };
        let end = rss_kib(pid).unwrap_or(0);
        json!({
            "pid": pid,
            "cpu_s": (cpu * 100.0).round() / 100.0,
            "cpu_percent": (cpu / elapsed * 1000.0).round() / 10.0,
            "rss_kib_start": self.rss_start,
            "rss_kib_peak": peak.max(end),
            "rss_kib_end": end,
        })
    }
}
