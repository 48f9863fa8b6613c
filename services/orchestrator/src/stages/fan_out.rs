//! Independent work spread over the robots a job holds: each robot takes the next item as soon
//! as it is free (a work queue, not a fixed split, so a slow episode does not hold back the
//! rest). Results come back in the items' order, whichever robot ran them; the first error
//! ends the whole run (the other robots' items in flight are dropped, i.e. cancelled).

use std::future::Future;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Runs `work(robot, item)` for every item across `robots` at once, at most one item per robot
/// at a time; the results in `items`' order.
pub async fn across_robots<S, T, R, E, Fut>(
    robots: &[S],
    items: &[T],
    work: impl Fn(S, T) -> Fut,
) -> Result<Vec<R>, E>
where
    S: Clone,
    T: Copy,
    Fut: Future<Output = Result<R, E>>,
{
    let next = AtomicUsize::new(0);
    let (next, work) = (&next, &work);
    let workers = robots.iter().map(|robot| async move {
        let mut done = vec![];
        loop {
            let i = next.fetch_add(1, Ordering::Relaxed);
            let Some(&item) = items.get(i) else {
                return Ok(done);
            };
            done.push((i, work(robot.clone(), item).await?));
        }
    });
    let mut all: Vec<(usize, R)> = futures::future::try_join_all(workers)
        .await?
        .into_iter()
        .flatten()
        .collect();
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
        across_robots(&ids, items, |robot, ms| async move {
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
        let ids = [0, 1];
        let started = AtomicUsize::new(0);
        let r: Result<Vec<()>, String> = across_robots(&ids, &[1u64, 2, 3, 4, 5], |_, item| {
            started.fetch_add(1, Ordering::Relaxed);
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
}
