//! Wall time (and peak memory) per stage of a job, for `match --timings`.
//!
//! The library wraps its stages in [`stage`] (`aliked`, and inside it `block1`, ...); a stage
//! started inside another on the same thread is named by the path of both (`aliked/block1`).
//! Nothing is recorded until [`enable`] is called; then each path sums its time and counts its
//! calls, in the order the stages first started. A stage nested in another is counted in both.
//! Stages that run at once on several threads add their times.

use std::cell::RefCell;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

static ON: AtomicBool = AtomicBool::new(false);
static LOG: Mutex<Vec<StageTime>> = Mutex::new(Vec::new());

thread_local! {
    /// The path of the stages running on this thread.
    static PATH: RefCell<String> = const { RefCell::new(String::new()) };
}

/// One stage's total.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct StageTime {
    /// `/`-separated: the parent stages, then this one.
    pub name: String,
    pub seconds: f64,
    pub calls: u32,
    /// The process's peak resident memory so far when the stage last ended (Linux's `VmHWM`;
    /// None elsewhere): where it grows is where the peak is made.
    pub peak_bytes: Option<u64>,
}

/// Starts recording (and forgets what was recorded before).
pub fn enable() {
    LOG.lock().unwrap_or_else(|e| e.into_inner()).clear();
    ON.store(true, Ordering::Relaxed);
}

/// Stops recording and returns the totals, in the order the stages first started.
pub fn take() -> Vec<StageTime> {
    ON.store(false, Ordering::Relaxed);
    std::mem::take(&mut *LOG.lock().unwrap_or_else(|e| e.into_inner()))
}

/// Whether stages are being recorded.
pub fn enabled() -> bool {
    ON.load(Ordering::Relaxed)
}

/// Runs `f` as the stage `name` (inside the stage running on this thread, if any), recording
/// its wall time when recording is on.
#[inline]
pub fn stage<T>(name: &str, f: impl FnOnce() -> T) -> T {
    let _stage = Stage::start(name);
    f()
}

/// A running stage, from [`Stage::start`] until it is dropped (guards end in the reverse order
/// of their starts, on the thread that started them).
#[must_use = "the stage ends when this is dropped"]
pub struct Stage {
    running: Option<Running>,
    /// Not `Send`: the path it pops is its thread's.
    _thread: std::marker::PhantomData<*const ()>,
}

struct Running {
    slot: usize,
    name: String,
    /// The length of this thread's path before this stage.
    outer: usize,
    start: Instant,
}

impl Stage {
    /// Starts the stage `name` inside the one running on this thread (a no-op when recording is
    /// off).
    pub fn start(name: &str) -> Self {
        let running = enabled().then(|| {
            let (outer, name) = PATH.with(|p| {
                let mut p = p.borrow_mut();
                let outer = p.len();
                if outer > 0 {
                    p.push('/');
                }
                p.push_str(name);
                (outer, p.clone())
            });
            let mut log = LOG.lock().unwrap_or_else(|e| e.into_inner());
            let slot = log.iter().position(|s| s.name == name).unwrap_or_else(|| {
                log.push(StageTime {
                    name: name.clone(),
                    seconds: 0.0,
                    calls: 0,
                    peak_bytes: None,
                });
                log.len() - 1
            });
            Running {
                slot,
                name,
                outer,
                start: Instant::now(),
            }
        });
        Stage {
            running,
            _thread: std::marker::PhantomData,
        }
    }
}

impl Drop for Stage {
    fn drop(&mut self) {
        let Some(r) = self.running.take() else {
            return;
        };
        let dt = r.start.elapsed().as_secs_f64();
        PATH.with(|p| p.borrow_mut().truncate(r.outer));
        let peak = peak_resident_bytes();
        let mut log = LOG.lock().unwrap_or_else(|e| e.into_inner());
        // `take` or `enable` may have emptied the log meanwhile.
        if let Some(s) = log.get_mut(r.slot).filter(|s| s.name == r.name) {
            s.seconds += dt;
            s.calls += 1;
            s.peak_bytes = peak;
        }
    }
}

/// `rayon::join(a, b)` with the stages of both named inside the stage running here, on
/// whichever threads they run (the path is per thread, and a join called from outside the
/// pool runs both on its workers).
pub fn join<A, B, RA, RB>(a: A, b: B) -> (RA, RB)
where
    A: FnOnce() -> RA + Send,
    B: FnOnce() -> RB + Send,
    RA: Send,
    RB: Send,
{
    if !enabled() {
        return rayon::join(a, b);
    }
    let path = PATH.with(|p| p.borrow().clone());
    let pa = path.clone();
    rayon::join(move || with_path(pa, a), move || with_path(path, b))
}

/// Runs `f` with this thread's stage path set to `path`, then restores it.
fn with_path<R>(path: String, f: impl FnOnce() -> R) -> R {
    let outer = PATH.with(|p| std::mem::replace(&mut *p.borrow_mut(), path));
    let r = f();
    PATH.with(|p| *p.borrow_mut() = outer);
    r
}

/// The process's peak resident set (`VmHWM` of `/proc/self/status`), where Linux gives it.
pub fn peak_resident_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// The totals as an indented table: one line per stage, its share of the top-level total.
pub fn report(stages: &[StageTime]) -> String {
    let top: f64 = stages
        .iter()
        .filter(|s| !s.name.contains('/'))
        .map(|s| s.seconds)
        .sum();
    let mut out =
        String::from("stage                                   seconds  calls  share  peak MB\n");
    // Each stage under its parent: ordered by the start order of its path's prefixes (a stage
    // that started inside a later sibling's time, on another thread, still sits with its own).
    let index = |name: &str| stages.iter().position(|s| s.name == name);
    let key = |name: &str| -> Vec<usize> {
        let mut k = Vec::new();
        for (i, _) in name.match_indices('/').chain([(name.len(), "")]) {
            k.extend(index(&name[..i]));
        }
        k
    };
    let mut order: Vec<&StageTime> = stages.iter().collect();
    order.sort_by_cached_key(|s| key(&s.name));
    for s in order {
        let depth = s.name.matches('/').count();
        let leaf = s.name.rsplit('/').next().unwrap_or(&s.name);
        let label = format!("{}{leaf}", "  ".repeat(depth));
        let share = if top > 0.0 {
            100.0 * s.seconds / top
        } else {
            0.0
        };
        let peak = s
            .peak_bytes
            .map_or("-".to_string(), |b| format!("{:.0}", b as f64 / 1e6));
        out.push_str(&format!(
            "{label:<38} {:>8.3} {:>6} {:>5.1}% {peak:>8}\n",
            s.seconds, s.calls, share
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stages_sum_their_calls_in_start_order_only_while_enabled() {
        // The only test of this module's global state.
        stage("before", || ());
        enable();
        for _ in 0..3 {
            stage("outer", || {
                stage("inner", || {
                    std::thread::sleep(std::time::Duration::from_millis(2))
                })
            });
        }
        stage("joined", || {
            join(
                || {
                    stage("left", || {
                        std::thread::sleep(std::time::Duration::from_millis(20))
                    })
                },
                || stage("right", || ()),
            )
        });
        stage("last", || ());
        // Other tests running at once may have recorded their own stages meanwhile.
        let got: Vec<StageTime> = take()
            .into_iter()
            .filter(|s| {
                let known = [
                    "outer",
                    "outer/inner",
                    "joined",
                    "joined/left",
                    "joined/right",
                ];
                known.contains(&s.name.as_str()) || s.name == "last"
            })
            .collect();
        stage("after", || ());
        let names: Vec<&str> = got.iter().map(|s| s.name.as_str()).collect();
        // The joined halves ran on the pool's threads, inside the stage of this one.
        let joined = ["joined", "joined/left", "joined/right"];
        assert_eq!(names[..2], ["outer", "outer/inner"]);
        assert_eq!(
            names[2..5].iter().filter(|n| joined.contains(n)).count(),
            3,
            "{names:?}"
        );
        assert_eq!(names[5], "last");
        assert_eq!(got[0].calls, 3);
        assert_eq!(got[1].calls, 3);
        assert!(got[1].seconds >= 0.006, "{got:?}");
        assert!(got[0].seconds >= got[1].seconds, "{got:?}");
        assert!(!take().iter().any(|s| s.name == "after"));
        let table = report(&got);
        assert!(table.contains("\n  inner"), "{table}");
        assert!(
            table.lines().nth(1).unwrap().starts_with("outer"),
            "{table}"
        );
    }

    #[test]
    fn the_report_puts_each_stage_under_its_parent_whatever_started_between() {
        // A sibling (on another thread) started between a stage and its first sub-stage.
        let st = |name: &str| StageTime {
            name: name.to_string(),
            seconds: 1.0,
            calls: 1,
            peak_bytes: None,
        };
        let log = [
            "f",
            "f/decode",
            "f/load",
            "f/decode/entropy",
            "m",
            "f/decode/idct",
        ];
        let table = report(&log.map(st));
        let labels: Vec<&str> = table.lines().skip(1).map(|l| l[..38].trim_end()).collect();
        assert_eq!(
            labels,
            ["f", "  decode", "    entropy", "    idct", "  load", "m"],
            "{table}"
        );
    }
}
