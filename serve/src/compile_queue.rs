//! Fair scheduling of compiles between tenants.
//!
//! The server runs at most `compile_workers` compilers at once. Each tenant may have at most
//! its `concurrent_compiles` quota running or waiting (more is `429` at once). Waiting
//! compiles queue per tenant, and a freed worker goes to the tenants in turn (round robin), so
//! one tenant's queue never delays another's beyond one compile. With two or more workers and
//! two or more tenants the last free worker is kept for a tenant that has nothing running: a
//! tenant flooding the pool with slow but allowed snippets holds at most `compile_workers - 1`
//! of them, and another tenant's compile starts at once.
//!
//! A [`Slot`] belongs to the compile, not to the request: the handler moves it into the
//! blocking task that runs the compiler, so a client that disconnects does not free a worker
//! its compiler still occupies.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};

use tokio::sync::oneshot;

/// Why a compile was not admitted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refused {
    /// The tenant already has its quota of compiles running or waiting.
    Quota,
    /// The server is shutting down.
    Closed,
}

/// The compile scheduler shared by every tenant of a server.
#[derive(Debug)]
pub struct CompileQueue {
    workers: usize,
    inner: Mutex<Inner>,
}

#[derive(Debug)]
struct Inner {
    running: usize,
    tenants: Vec<TenantQueue>,
    /// The tenant the next freed worker is offered to first.
    next: usize,
    closed: bool,
}

#[derive(Debug, Default)]
struct TenantQueue {
    running: usize,
    waiting: VecDeque<oneshot::Sender<()>>,
    quota: usize,
}

/// The right to run one compiler; dropping it frees the worker for the next tenant in turn.
#[derive(Debug)]
pub struct Slot {
    queue: Arc<CompileQueue>,
    tenant: usize,
}

impl Drop for Slot {
    fn drop(&mut self) {
        self.queue.release(self.tenant);
    }
}

impl CompileQueue {
    /// A queue over `workers` compilers for tenants with these `quotas` (by tenant index).
    pub fn new(workers: usize, quotas: &[usize]) -> Arc<Self> {
        let tenants = quotas.iter().map(|q| TenantQueue { quota: (*q).max(1), ..TenantQueue::default() }).collect();
        Arc::new(CompileQueue {
            workers: workers.max(1),
            inner: Mutex::new(Inner { running: 0, tenants, next: 0, closed: false }),
        })
    }

    /// Waits for a worker for `tenant`'s compile, or refuses it at once when the tenant is at
    /// its quota. Dropping the future before it resolves gives the place in the queue up.
    pub async fn acquire(self: &Arc<Self>, tenant: usize) -> Result<Slot, Refused> {
        let rx = {
            let mut inner = self.lock();
            if inner.closed {
                return Err(Refused::Closed);
            }
            // Places held by requests that are gone do not count against the quota.
            inner.tenants[tenant].waiting.retain(|tx| !tx.is_closed());
            let t = &inner.tenants[tenant];
            if t.running + t.waiting.len() >= t.quota {
                return Err(Refused::Quota);
            }
            if t.waiting.is_empty() && self.may_start(&inner, tenant) {
                inner.running += 1;
                inner.tenants[tenant].running += 1;
                inner.next = (tenant + 1) % inner.tenants.len();
                return Ok(Slot { queue: self.clone(), tenant });
            }
            let (tx, rx) = oneshot::channel();
            inner.tenants[tenant].waiting.push_back(tx);
            rx
        };
        // A sender dropped without a grant means the queue closed.
        match rx.await {
            Ok(()) => Ok(Slot { queue: self.clone(), tenant }),
            Err(_) => Err(Refused::Closed),
        }
    }

    /// Refuses every waiting and future compile (shutdown); running ones finish.
    pub fn close(&self) {
        let mut inner = self.lock();
        inner.closed = true;
        for t in &mut inner.tenants {
            t.waiting.clear();
        }
    }

    /// Compilers running now.
    pub fn running(&self) -> usize {
        self.lock().running
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Whether `tenant` may start one more compiler now: a worker is free, and it is not the
    /// last free one unless the tenant has none running (the reserve for other tenants; a
    /// server with one tenant or one worker keeps none).
    fn may_start(&self, inner: &Inner, tenant: usize) -> bool {
        let free = self.workers - inner.running;
        let reserve = self.workers > 1 && inner.tenants.len() > 1;
        free > 1 || (free == 1 && (!reserve || inner.tenants[tenant].running == 0))
    }

    fn release(&self, tenant: usize) {
        let mut inner = self.lock();
        inner.running -= 1;
        inner.tenants[tenant].running -= 1;
        self.dispatch(&mut inner);
    }

    /// Hands free workers to waiting compiles, one tenant at a time in turn.
    fn dispatch(&self, inner: &mut Inner) {
        let n = inner.tenants.len();
        loop {
            let mut granted = false;
            for step in 0..n {
                let t = (inner.next + step) % n;
                if inner.tenants[t].waiting.is_empty() || !self.may_start(inner, t) {
                    continue;
                }
                // A waiter whose request is gone has dropped its receiver: skip it.
                while let Some(tx) = inner.tenants[t].waiting.pop_front() {
                    if tx.send(()).is_ok() {
                        inner.running += 1;
                        inner.tenants[t].running += 1;
                        granted = true;
                        break;
                    }
                }
                if granted {
                    inner.next = (t + 1) % n;
                    break;
                }
            }
            if !granted {
                return;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn now<T>(f: impl std::future::Future<Output = T>) -> Option<T> {
        let rt = tokio::runtime::Builder::new_current_thread().enable_time().build().unwrap();
        rt.block_on(async { tokio::time::timeout(std::time::Duration::from_millis(50), f).await.ok() })
    }

    #[test]
    fn a_tenant_alone_keeps_the_last_worker_free_for_others() {
        let rt = tokio::runtime::Builder::new_current_thread().enable_time().build().unwrap();
        rt.block_on(async {
            let q = CompileQueue::new(2, &[4, 4]);
            let a1 = q.acquire(0).await.unwrap();
            // The second worker is the last free one: tenant 0 waits, tenant 1 gets it.
            let a2 = tokio::spawn({
                let q = q.clone();
                async move { q.acquire(0).await }
            });
            tokio::task::yield_now().await;
            assert_eq!(q.running(), 1);
            let b1 = q.acquire(1).await.unwrap();
            assert_eq!(q.running(), 2);
            drop(b1);
            // The freed worker is again the last one: still kept for a tenant with none.
            tokio::task::yield_now().await;
            assert_eq!(q.running(), 1);
            drop(a1);
            let a2 = a2.await.unwrap().unwrap();
            assert_eq!(q.running(), 1);
            drop(a2);
            assert_eq!(q.running(), 0);
        });
    }

    #[test]
    fn a_server_with_one_tenant_uses_every_worker() {
        let rt = tokio::runtime::Builder::new_current_thread().enable_time().build().unwrap();
        rt.block_on(async {
            let q = CompileQueue::new(2, &[4]);
            let a = q.acquire(0).await.unwrap();
            let b = q.acquire(0).await.unwrap();
            assert_eq!(q.running(), 2);
            drop((a, b));
        });
    }

    #[test]
    fn freed_workers_go_to_the_tenants_in_turn() {
        let rt = tokio::runtime::Builder::new_current_thread().enable_time().build().unwrap();
        rt.block_on(async {
            let q = CompileQueue::new(1, &[8, 8, 8]);
            let order = Arc::new(Mutex::new(Vec::new()));
            let first = q.acquire(0).await.unwrap();
            let mut tasks = Vec::new();
            // Tenant 0 queues three, then tenants 1 and 2 one each.
            for t in [0, 0, 0, 1, 2] {
                let (q, order) = (q.clone(), order.clone());
                tasks.push(tokio::spawn(async move {
                    let slot = q.acquire(t).await.unwrap();
                    order.lock().unwrap().push(t);
                    tokio::task::yield_now().await;
                    drop(slot);
                }));
                tokio::task::yield_now().await;
            }
            drop(first);
            for t in tasks {
                t.await.unwrap();
            }
            assert_eq!(*order.lock().unwrap(), vec![1, 2, 0, 0, 0]);
        });
    }

    #[test]
    fn quotas_refuse_at_once_and_a_gone_waiter_is_skipped() {
        let q = CompileQueue::new(1, &[2, 1]);
        let held = now(q.acquire(1)).unwrap().unwrap();
        assert_eq!(now(q.acquire(1)).unwrap().unwrap_err(), Refused::Quota);
        // Tenant 0 waits, then gives up (its client disconnected): it is skipped.
        assert!(now(q.acquire(0)).is_none());
        drop(held);
        assert_eq!(q.running(), 0);
        let again = now(q.acquire(0)).unwrap().unwrap();
        assert_eq!(q.running(), 1);
        q.close();
        drop(again);
        assert_eq!(now(q.acquire(0)).unwrap().unwrap_err(), Refused::Closed);
    }
}
