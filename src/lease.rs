//! One driver per arm: the lease a client holds (and keeps renewing) while it moves the arm.
//! The rules live here, without I/O, so a real arm's driver enforces the same ones as the
//! simulator: an expired lease is no lease, acquiring with the id one holds renews it, and a
//! motion presenting anything but the current lease's id is refused, naming the holder.

use std::time::{Duration, Instant};

/// A lease's ttl when the client asks for none.
pub const DEFAULT_TTL: Duration = Duration::from_secs(10);
/// The longest ttl granted: a driver that died frees the arm within this.
pub const MAX_TTL: Duration = Duration::from_secs(300);

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LeaseError {
    #[error("the arm is leased to {holder} for another {remaining_s:.1} s; {hint}")]
    Held {
        holder: String,
        remaining_s: f64,
        hint: &'static str,
    },
    #[error("{0}")]
    Invalid(String),
}

#[derive(Debug, Clone)]
struct Held {
    id: String,
    holder: String,
    expires: Instant,
}

/// The arm's lease, if any.
#[derive(Debug, Default)]
pub struct LeaseTable {
    current: Option<Held>,
}

fn check_id(id: &str) -> Result<(), LeaseError> {
    let ok = (16..=128).contains(&id.len())
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
    if ok {
        Ok(())
    } else {
        Err(LeaseError::Invalid(
            "lease_id must be 16-128 characters of [A-Za-z0-9_-] (a random secret)".into(),
        ))
    }
}

impl LeaseTable {
    /// The lease held at `now` (an expired one is dropped).
    fn live(&mut self, now: Instant) -> Option<&Held> {
        if self.current.as_ref().is_some_and(|h| h.expires <= now) {
            self.current = None;
        }
        self.current.as_ref()
    }

    fn held_error(h: &Held, now: Instant, hint: &'static str) -> LeaseError {
        LeaseError::Held {
            holder: h.holder.clone(),
            remaining_s: h.expires.saturating_duration_since(now).as_secs_f64(),
            hint,
        }
    }

    /// Grants (or renews, for the id that holds it) the lease for `ttl` (0 = [`DEFAULT_TTL`]).
    pub fn acquire(
        &mut self,
        now: Instant,
        id: &str,
        holder: &str,
        ttl: Duration,
    ) -> Result<Duration, LeaseError> {
        check_id(id)?;
        if holder.is_empty() || holder.len() > 128 || holder.chars().any(char::is_control) {
            return Err(LeaseError::Invalid(
                "holder must be 1-128 printable characters".into(),
            ));
        }
        if ttl > MAX_TTL {
            return Err(LeaseError::Invalid(format!(
                "ttl_s = {:.1} is too long: at most {} s",
                ttl.as_secs_f64(),
                MAX_TTL.as_secs()
            )));
        }
        let ttl = if ttl.is_zero() { DEFAULT_TTL } else { ttl };
        if let Some(h) = self.live(now)
            && h.id != id
        {
            return Err(Self::held_error(
                h,
                now,
                "wait for it to be released or expire",
            ));
        }
        self.current = Some(Held {
            id: id.into(),
            holder: holder.into(),
            expires: now + ttl,
        });
        Ok(ttl)
    }

    /// Ends the lease `id` holds; false if it holds none.
    pub fn release(&mut self, now: Instant, id: &str) -> bool {
        if self.live(now).is_some_and(|h| h.id == id) {
            self.current = None;
            return true;
        }
        false
    }

    /// May a caller presenting `presented` move the arm? Yes when nobody holds the lease or
    /// it presents the lease's id.
    pub fn check(&mut self, now: Instant, presented: Option<&str>) -> Result<(), LeaseError> {
        match self.live(now) {
            Some(h) if Some(h.id.as_str()) != presented => Err(Self::held_error(
                h,
                now,
                "motions need its id in the x-miles-lease metadata",
            )),
            _ => Ok(()),
        }
    }

    /// Who holds the lease at `now`, and for how long still.
    pub fn holder(&mut self, now: Instant) -> Option<(String, Duration)> {
        self.live(now)
            .map(|h| (h.holder.clone(), h.expires.saturating_duration_since(now)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const A: &str = "aaaaaaaaaaaaaaaa";
    const B: &str = "bbbbbbbbbbbbbbbb";

    #[test]
    fn one_holder_at_a_time_until_release_or_expiry() {
        let t0 = Instant::now();
        let mut l = LeaseTable::default();
        assert!(
            l.check(t0, None).is_ok(),
            "nobody holds it: anyone may move"
        );
        l.acquire(t0, A, "daemon", Duration::from_secs(5)).unwrap();
        assert!(l.check(t0, Some(A)).is_ok());
        let e = l.check(t0, None).unwrap_err();
        assert!(e.to_string().contains("leased to daemon"), "{e}");
        assert!(matches!(
            l.acquire(t0, B, "script", Duration::ZERO),
            Err(LeaseError::Held { .. })
        ));
        // Renewing extends it.
        l.acquire(
            t0 + Duration::from_secs(4),
            A,
            "daemon",
            Duration::from_secs(5),
        )
        .unwrap();
        assert!(l.check(t0 + Duration::from_secs(8), Some(B)).is_err());
        // Expired: the arm is free.
        assert!(l.check(t0 + Duration::from_secs(10), Some(B)).is_ok());
        assert!(l.holder(t0 + Duration::from_secs(10)).is_none());
        l.acquire(t0 + Duration::from_secs(10), B, "script", Duration::ZERO)
            .unwrap();
        assert!(!l.release(t0 + Duration::from_secs(11), A));
        assert!(l.release(t0 + Duration::from_secs(11), B));
        assert!(l.check(t0 + Duration::from_secs(11), None).is_ok());
    }

    #[test]
    fn bad_ids_holders_and_ttls_are_refused() {
        let t0 = Instant::now();
        let mut l = LeaseTable::default();
        for id in ["short", "has space in it 12345", &"x".repeat(129)] {
            assert!(matches!(
                l.acquire(t0, id, "h", Duration::ZERO),
                Err(LeaseError::Invalid(_))
            ));
        }
        assert!(l.acquire(t0, A, "", Duration::ZERO).is_err());
        assert!(l.acquire(t0, A, "h", Duration::from_secs(301)).is_err());
        assert_eq!(l.acquire(t0, A, "h", Duration::ZERO).unwrap(), DEFAULT_TTL);
    }
}
