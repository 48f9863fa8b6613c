//! Independent work spread over the robots a job holds: each robot takes the next item as soon
//! as it is free (a work queue, not a fixed split, so a slow episode does not hold back the
//! rest). Each robot's worker is a task of its own, so the daemon's share of an episode (image
//! registration, the policy loop's bookkeeping) runs on as many cores as there are robots.
//! Results come back in the items' order, whichever robot ran them; the first error ends the
//! whole run, and dropping the run (a cancelled job) aborts every worker with its episode.

use std::future::Future;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use tokio::task::JoinSet;

/// Runs `work(robot, item)` for every item across `robots` at once, at most one item per robot
/// at a time; the results in `items`' order.
pub async fn across_robots<S, T, R, E, F, Fut>(
    robots: Vec<S>,
    items: Vec<T>,
    work: F,
) -> Result<Vec<R>, E>
where
    S: Clone + Send + 'static,
    T: Copy + Send + Sync + 'static,
    R: Send + 'static,
    E: Send + 'static,
    F: Fn(S, T) -> Fut + Send + Sync + 'static,
    Fut: Future<Output = Result<R, E>> + Send + 'static,
{
    let n = items.len();
    let (next, items, work) = (
        Arc::new(AtomicUsize::new(0)),
        Arc::new(items),
        Arc::new(work),
    );
    let mut workers = JoinSet::new();
    for robot in robots {
        let (next, items, work) = (next.clone(), items.clone(), work.clone());
        workers.spawn(async move {
            let mut done = vec![];
            loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(&item) = items.get(i) else {
                    return Ok(done);
                };
                done.push((i, work(robot.clone(), item).await?));
            }
        });
    }
    let mut all: Vec<(usize, R)> = Vec::with_capacity(n);
    while let Some(joined) = workers.join_next().await {
        match joined {
            Ok(Ok(done)) => all.extend(done),
            // Returning drops the set: the other workers are aborted.
            Ok(Err(e)) => return Err(e),
            Err(e) if e.is_panic() => std::panic::resume_unwind(e.into_panic()),
            Err(e) => unreachable!("a worker of a live set was cancelled: {e}"),
        }
    }
    all.sort_by_key(|(i, _)| *i);
    Ok(all.into_iter().map(|(_, r)| r).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    /// Each robot sleeps for the item's milliseconds and reports who ran it.
    async fn run(robots: usize, items: &[u64]) -> Result<Vec<(u64, usize)>, String> {
        let ids: Vec<usize> = (0..robots).collect();
        across_robots(ids, items.to_vec(), |robot, ms| async move {
            tokio::time::sleep(Duration::from_millis(ms)).await;
            Ok((ms, robot))
        })
        .await
    }

    #[tokio::test]
    async fn results_keep_the_items_order_and_every_robot_works() {
        let t0 = std::time::Instant::now();
        let out = run(2, &[100, 10, 10, 10, 20]).await.unwrap();
        let order: Vec<u64> = out.iter().map(|(ms, _)| *ms).collect();
        assert_eq!(order, [100, 10, 10, 10, 20]);
        // Robot 0 runs 100 ms; robot 1 meanwhile runs the other four (50 ms).
        assert_eq!(out[0].1, 0);
        assert!(out[1..].iter().all(|(_, r)| *r == 1), "{out:?}");
        assert!(t0.elapsed() >= Duration::from_millis(100));
    }

    #[tokio::test]
    async fn one_robot_runs_the_items_one_after_another() {
        let t0 = std::time::Instant::now();
        let out = run(1, &[10, 20, 30]).await.unwrap();
        assert!(out.iter().all(|(_, r)| *r == 0));
        assert!(t0.elapsed() >= Duration::from_millis(60));
    }

    #[tokio::test]
    async fn the_first_error_ends_the_run() {
        let started = Arc::new(AtomicUsize::new(0));
        let counter = started.clone();
        let r: Result<Vec<()>, String> =
            across_robots(vec![0, 1], vec![1u64, 2, 3, 4, 5], move |_, item| {
                counter.fetch_add(1, Ordering::Relaxed);
                async move {
                    // Item 2 fails long before item 1 would end.
                    let ms = if item == 2 { 1 } else { 200 };
                    tokio::time::sleep(Duration::from_millis(ms)).await;
                    if item == 2 {
                        Err(format!("item {item}"))
                    } else {
                        Ok(())
                    }
                }
            })
            .await;
        assert_eq!(r.unwrap_err(), "item 2");
        assert_eq!(
            started.load(Ordering::Relaxed),
            2,
            "nothing starts after the error"
        );
    }

    /// Work that blocks its thread (the daemon's image registration does) still runs on both
    /// robots at once: each waits, without yielding, until the other has started too.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn blocking_work_on_two_robots_runs_at_once() {
        let arrived = Arc::new(AtomicUsize::new(0));
        let both = across_robots(vec![0, 1], vec![(), ()], move |_, ()| {
            let arrived = arrived.clone();
            async move {
                arrived.fetch_add(1, Ordering::SeqCst);
                let t0 = std::time::Instant::now();
                while arrived.load(Ordering::SeqCst) < 2 && t0.elapsed() < Duration::from_secs(5) {
                    std::thread::sleep(Duration::from_millis(1));
                }
                Ok::<_, ()>(arrived.load(Ordering::SeqCst) == 2)
            }
        })
        .await
        .unwrap();
        assert_eq!(both, [true, true]);
    }
}
