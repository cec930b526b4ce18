//! A small hook through which the generation core reports its work (today: frames per decode
//! call) to whoever runs it; the server implements it as a Prometheus histogram. The observer is
//! per thread, set for the span of one call with [`observe`], like `metrics`' local recorder.

use std::cell::RefCell;
use std::sync::Arc;

/// Receives the core's reports while a generator runs on this thread.
pub trait GenerationObserver: Send + Sync {
    /// A decode call over `frames` frames is about to run.
    fn decode_batch(&self, frames: usize);
}

thread_local! {
    static OBSERVER: RefCell<Option<Arc<dyn GenerationObserver>>> = const { RefCell::new(None) };
}

/// Puts the previous observer back when dropped (also on unwind).
struct Restore(Option<Arc<dyn GenerationObserver>>);

impl Drop for Restore {
    fn drop(&mut self) {
        let previous = self.0.take();
        OBSERVER.with(|o| *o.borrow_mut() = previous);
    }
}

/// Run `f` with `observer` receiving this thread's reports; the previous observer comes back after.
pub fn observe<T>(observer: Arc<dyn GenerationObserver>, f: impl FnOnce() -> T) -> T {
    let previous = OBSERVER.with(|o| o.borrow_mut().replace(observer));
    let _restore = Restore(previous);
    f()
}

/// Report a decode call over `frames` frames to this thread's observer, if any.
pub fn report_decode_batch(frames: usize) {
    let observer = OBSERVER.with(|o| o.borrow().clone());
    if let Some(observer) = observer {
        observer.decode_batch(frames);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;

    #[derive(Default)]
    struct Log(Mutex<Vec<usize>>);

    impl GenerationObserver for Log {
        fn decode_batch(&self, frames: usize) {
            if let Ok(mut v) = self.0.lock() {
                v.push(frames);
            }
        }
    }

    #[test]
    fn reports_reach_the_scoped_observer_only() {
        let log = Arc::new(Log::default());
        report_decode_batch(1);
        observe(log.clone(), || {
            report_decode_batch(8);
            report_decode_batch(3);
        });
        report_decode_batch(2);
        assert_eq!(*log.0.lock().unwrap(), vec![8, 3]);
    }
}
