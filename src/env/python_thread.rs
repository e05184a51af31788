//! One OS thread for all Python work.
//!
//! MuJoCo's GL contexts belong to the thread that made them, and Python's garbage collector
//! frees objects on whichever thread happens to allocate. Driving envs from several Rust
//! threads therefore deadlocks inside the renderer. Every call into Python goes through
//! [`with_python`], which runs the closure on one dedicated thread and waits for it, so the
//! bridge is safe to use from any thread.

use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::sync::mpsc::{channel, sync_channel, Sender};
use std::sync::{Mutex, OnceLock};
use std::thread::ThreadId;

use pyo3::Python;

type Job = Box<dyn FnOnce() + Send + 'static>;

struct PythonThread {
    jobs: Mutex<Sender<Job>>,
    id: ThreadId,
}

static THREAD: OnceLock<PythonThread> = OnceLock::new();

fn thread() -> &'static PythonThread {
    THREAD.get_or_init(|| {
        let (jobs, inbox) = channel::<Job>();
        let handle = std::thread::Builder::new()
            .name("python".into())
            .spawn(move || {
                Python::initialize();
                for job in inbox {
                    job();
                }
            })
            .expect("cannot start the Python thread");
        PythonThread { jobs: Mutex::new(jobs), id: handle.thread().id() }
    })
}

/// Run `f` with the GIL on the Python thread, and return its result (or re-raise its panic).
pub fn with_python<F, R>(f: F) -> R
where
    F: for<'py> FnOnce(Python<'py>) -> R + Send,
    R: Send,
{
    let t = thread();
    if std::thread::current().id() == t.id {
        return Python::attach(f);
    }
    let (done, result) = sync_channel(1);
    let job: Box<dyn FnOnce() + Send + '_> = Box::new(move || {
        let _ = done.send(catch_unwind(AssertUnwindSafe(|| Python::attach(f))));
    });
    // SAFETY: the job borrows from this stack frame, and this function does not return
    // before the job has run to completion: `result.recv()` waits for its send, which
    // happens after `f` returned or panicked (the panic is caught inside the job).
    let job: Job = unsafe { std::mem::transmute::<Box<dyn FnOnce() + Send + '_>, Job>(job) };
    t.jobs.lock().unwrap_or_else(|e| e.into_inner()).send(job).expect("the Python thread has stopped");
    match result.recv().expect("the Python thread dropped a job") {
        Ok(r) => r,
        Err(panic) => resume_unwind(panic),
    }
}
