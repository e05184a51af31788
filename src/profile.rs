//! Wall time by named phase, and the GEMM work inside each, for `cip bench actor-critic
//! --phases`. Off unless a bench calls [`start`]: a span or a product then costs one
//! thread-local read.
//!
//! Spans nest: a span opened inside "actor step" is kept as "actor step/backward". Each
//! total is inclusive of the spans inside it, and a product counts towards every span that
//! encloses it. The clock is the host's, so on an asynchronous device (CUDA) a phase's time
//! is the time to queue it; the bench reads phases on the CPU only.

use std::cell::RefCell;
use std::time::Instant;

/// What one phase cost over every time it ran.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Totals {
    pub seconds: f64,
    /// Time inside the GEMM kernels, and their floating-point operations (2 m n k each).
    pub gemm_seconds: f64,
    pub gemm_flops: f64,
}

#[derive(Default)]
struct Profile {
    stack: Vec<&'static str>,
    /// Phases by path, in the order they first opened.
    totals: Vec<(String, Totals)>,
}

impl Profile {
    fn entry(&mut self, path: String) -> &mut Totals {
        let i = match self.totals.iter().position(|(p, _)| *p == path) {
            Some(i) => i,
            None => {
                self.totals.push((path, Totals::default()));
                self.totals.len() - 1
            }
        };
        &mut self.totals[i].1
    }
}

thread_local! {
    static PROFILE: RefCell<Option<Profile>> = const { RefCell::new(None) };
}

/// Start recording on this thread (dropping what an earlier [`start`] recorded).
pub fn start() {
    PROFILE.with(|p| *p.borrow_mut() = Some(Profile::default()));
}

/// Stop recording; every phase's path and totals, as a tree: the phases in the order they
/// first opened, each followed by the phases inside it.
pub fn finish() -> Vec<(String, Totals)> {
    let totals = PROFILE.with(|p| p.borrow_mut().take().map(|p| p.totals).unwrap_or_default());
    let opened = |path: &str| totals.iter().position(|(p, _)| p == path).unwrap_or(usize::MAX);
    // A phase's place: when each of its enclosing paths, and then it, first opened.
    let place = |path: &str| -> Vec<usize> {
        path.match_indices('/').map(|(i, _)| opened(&path[..i])).chain([opened(path)]).collect()
    };
    let mut tree: Vec<(Vec<usize>, (String, Totals))> = totals.iter().map(|t| (place(&t.0), t.clone())).collect();
    tree.sort_by(|a, b| a.0.cmp(&b.0));
    tree.into_iter().map(|(_, t)| t).collect()
}

/// An open phase; it closes when dropped.
pub struct Span {
    start: Instant,
}

/// Open the phase `name` inside the phases open now, if recording (`None` otherwise).
#[must_use = "the phase closes when the span is dropped"]
pub fn span(name: &'static str) -> Option<Span> {
    PROFILE.with(|p| {
        let mut p = p.borrow_mut();
        let p = p.as_mut()?;
        p.stack.push(name);
        let path = p.stack.join("/");
        p.entry(path);
        Some(Span { start: Instant::now() })
    })
}

/// `f()` as the phase `name`.
pub fn timed<R>(name: &'static str, f: impl FnOnce() -> R) -> R {
    let _span = span(name);
    f()
}

impl Drop for Span {
    fn drop(&mut self) {
        let seconds = self.start.elapsed().as_secs_f64();
        PROFILE.with(|p| {
            if let Some(p) = p.borrow_mut().as_mut() {
                let path = p.stack.join("/");
                p.entry(path).seconds += seconds;
                p.stack.pop();
            }
        });
    }
}

/// Run the product of an (m x k) and a (k x n) matrix, counted towards every open phase.
pub fn gemm<R>(m: usize, n: usize, k: usize, product: impl FnOnce() -> R) -> R {
    if PROFILE.with(|p| p.borrow().is_none()) {
        return product();
    }
    let start = Instant::now();
    let out = product();
    let seconds = start.elapsed().as_secs_f64();
    PROFILE.with(|p| {
        if let Some(p) = p.borrow_mut().as_mut() {
            for depth in 1..=p.stack.len() {
                let t = p.entry(p.stack[..depth].join("/"));
                t.gemm_seconds += seconds;
                t.gemm_flops += 2.0 * (m * n * k) as f64;
            }
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spans_nest_and_products_count_towards_every_enclosing_phase() {
        assert!(span("off").is_none());
        start();
        {
            let _outer = span("outer");
            {
                let _inner = span("inner");
                gemm(2, 3, 4, || ());
            }
            gemm(1, 1, 1, || ());
        }
        timed("second", || timed("inner", || ()));
        timed("outer", || timed("later", || ()));
        let t = finish();
        let paths: Vec<&str> = t.iter().map(|(p, _)| p.as_str()).collect();
        assert_eq!(paths, ["outer", "outer/inner", "outer/later", "second", "second/inner"]);
        assert_eq!((t[0].1.gemm_flops, t[1].1.gemm_flops), (50.0, 48.0));
        assert!(t[0].1.seconds >= t[1].1.seconds);
        assert!(finish().is_empty(), "finish stops the recording");
    }
}
