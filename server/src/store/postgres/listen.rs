//! How a node hears of other nodes' commits: `LISTEN` on a connection of its own,
//! made again after it breaks; the follower re-reads the catalog after every wake-up.

use super::{PostgresStore, CHANNEL};
use crate::sync::Locked;
use postgres::fallible_iterator::FallibleIterator;
use std::time::Duration;

impl PostgresStore {
    /// A notification, a dropped connection (it is made again next time) or the timeout:
    /// whichever comes first. The caller re-reads the heads after each, so a lost
    /// notification only delays a change by one timeout.
    pub(super) fn wait_for_notification(&self, timeout: Duration) {
        let mut slot = self.listener.locked();
        if slot.is_none() {
            match self
                .tls
                .connect(&self.config)
                .and_then(|mut c| c.batch_execute(&format!("LISTEN {CHANNEL}")).map(|_| c))
            {
                Ok(c) => *slot = Some(c),
                Err(e) => {
                    tracing::warn!(error = %e, "cannot LISTEN for other nodes' changes; polling");
                    drop(slot);
                    std::thread::sleep(timeout);
                    return;
                }
            }
        }
        let failed = {
            let mut n = slot.as_mut().expect("set above").notifications();
            let first = n.timeout_iter(timeout).next().err();
            if first.is_none() {
                // Drain what else arrived: one catch-up covers them all.
                while let Ok(Some(_)) = n.iter().next() {}
            }
            first
        };
        if let Some(e) = failed {
            tracing::warn!(error = %e, "the LISTEN connection failed; making it again");
            *slot = None;
        }
    }
}
