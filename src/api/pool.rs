//! The bounded pool that runs decoding and encoding off the async runtime.
//!
//! A request takes a place ([`EncodePool::admit`]) before its body is read, so a full pool refuses
//! before reading a byte and at most `workers + queue` bodies wait in memory.
//! A fixed number of threads take jobs from a bounded queue. When the queue is full, `run` fails at
//! once with [`PoolError::Busy`] (the API answers 503 with Retry-After) rather than queueing without
//! bound: under overload, latency stays bounded and the client decides when to retry.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{SyncSender, TrySendError, sync_channel};

type Job = Box<dyn FnOnce() + Send>;

#[derive(Debug, thiserror::Error)]
pub enum PoolError {
    #[error("the encoding queue is full")]
    Busy,
    #[error("the job panicked")]
    Panicked,
}

pub struct EncodePool {
    tx: SyncSender<Job>,
    /// Requests admitted: reading their body, queued or running.
    admitted: Arc<AtomicUsize>,
    capacity: usize,
}

/// A place in the pool, taken before a request's body is read and held until its job has run, so
/// at most `capacity` bodies are in memory and a full pool refuses before reading a byte.
pub struct Admission {
    admitted: Arc<AtomicUsize>,
}

impl Drop for Admission {
    fn drop(&mut self) {
        self.admitted.fetch_sub(1, Ordering::SeqCst);
    }
}

impl EncodePool {
    /// `workers` threads and room for `queue` waiting jobs.
    pub fn new(workers: usize, queue: usize) -> Self {
        let capacity = workers.max(1) + queue;
        // Admission bounds what is sent, so the channel never refuses an admitted job.
        let (tx, rx) = sync_channel::<Job>(capacity);
        let rx = Arc::new(std::sync::Mutex::new(rx));
        for i in 0..workers.max(1) {
            let rx = Arc::clone(&rx);
            std::thread::Builder::new()
                .name(format!("panoloc-encode-{i}"))
                .spawn(move || {
                    loop {
                        // The lock is held only while waiting for the next job, never while running one.
                        let job = match rx.lock().map(|r| r.recv()) {
                            Ok(Ok(job)) => job,
                            _ => return,
                        };
                        job();
                    }
                })
                .expect("spawning an encode thread");
        }
        Self { tx, admitted: Arc::new(AtomicUsize::new(0)), capacity }
    }

    /// Takes a place, or fails at once when every place is taken.
    pub fn admit(&self) -> Result<Admission, PoolError> {
        let capacity = self.capacity;
        self.admitted
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| (n < capacity).then_some(n + 1))
            .map_err(|_| PoolError::Busy)?;
        Ok(Admission { admitted: Arc::clone(&self.admitted) })
    }

    /// Runs `f` on a pool thread; fails at once when the queue is full.
    pub async fn run<T: Send + 'static>(&self, f: impl FnOnce() -> T + Send + 'static) -> Result<T, PoolError> {
        let admission = self.admit()?;
        self.run_admitted(admission, f).await
    }

    /// Runs `f` on a pool thread in the place `admission` holds (given back when `f` has run).
    pub async fn run_admitted<T: Send + 'static>(
        &self,
        admission: Admission,
        f: impl FnOnce() -> T + Send + 'static,
    ) -> Result<T, PoolError> {
        let (done, result) = tokio::sync::oneshot::channel();
        let job: Job = Box::new(move || {
            let outcome = catch_unwind(AssertUnwindSafe(f));
            drop(admission);
            let _ = done.send(outcome);
        });
        match self.tx.try_send(job) {
            Ok(()) => {}
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => return Err(PoolError::Busy),
        }
        match result.await {
            Ok(Ok(value)) => Ok(value),
            _ => Err(PoolError::Panicked),
        }
    }

    /// Requests admitted now (reading their body, queued or running).
    pub fn depth(&self) -> usize {
        self.admitted.load(Ordering::SeqCst)
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Barrier;

    #[tokio::test]
    async fn refuses_at_once_when_full_and_recovers() {
        let pool = Arc::new(EncodePool::new(1, 1));
        let gate = Arc::new(Barrier::new(2));
        // One job runs (blocked on the gate), one waits in the queue: the pool is full.
        let running = {
            let (pool, gate) = (Arc::clone(&pool), Arc::clone(&gate));
            tokio::spawn(async move { pool.run(move || gate.wait()).await.map(|_| ()) })
        };
        while pool.depth() < 1 {
            tokio::task::yield_now().await;
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
        let queued = {
            let pool = Arc::clone(&pool);
            tokio::spawn(async move { pool.run(|| 2).await })
        };
        while pool.depth() < 2 {
            tokio::task::yield_now().await;
        }
        assert!(matches!(pool.run(|| 3).await, Err(PoolError::Busy)));
        gate.wait();
        running.await.unwrap().unwrap();
        assert_eq!(queued.await.unwrap().unwrap(), 2);
        assert_eq!(pool.run(|| 4).await.unwrap(), 4);
        assert_eq!(pool.depth(), 0);
    }

    #[tokio::test]
    async fn an_admission_holds_its_place_until_its_job_has_run() {
        let pool = EncodePool::new(1, 0);
        let admission = pool.admit().unwrap();
        assert!(matches!(pool.admit(), Err(PoolError::Busy)), "one place, taken");
        assert!(matches!(pool.run(|| 1).await, Err(PoolError::Busy)));
        assert_eq!(pool.run_admitted(admission, || 2).await.unwrap(), 2);
        assert_eq!(pool.depth(), 0);
        drop(pool.admit().unwrap());
        assert_eq!(pool.run(|| 3).await.unwrap(), 3);
    }

    #[tokio::test]
    async fn a_panicking_job_is_an_error_not_a_dead_pool() {
        let pool = EncodePool::new(1, 1);
        assert!(matches!(pool.run(|| panic!("boom")).await, Err(PoolError::Panicked)));
        assert_eq!(pool.run(|| 5).await.unwrap(), 5);
    }
}
