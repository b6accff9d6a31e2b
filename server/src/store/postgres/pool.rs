//! A small connection pool: at most `max` connections, each with its statements
//! prepared once; failed connections are dropped and replaced (module notes above).

use super::super::{Result, StoreError};
use crate::sync::Locked;
use postgres::types::ToSql;
use postgres::{Client, Config, Row, Statement};
use std::collections::HashMap;
use std::sync::{Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

pub type PgResult<T> = std::result::Result<T, postgres::Error>;
pub type Params<'a> = &'a [&'a (dyn ToSql + Sync)];

/// Default most connections one store opens.
pub const DEFAULT_POOL_SIZE: usize = 16;

pub fn be(e: postgres::Error) -> StoreError {
    // The driver's message leaves its cause out ("error performing TLS handshake"): add it.
    let mut text = format!("postgres: {e}");
    let mut cause = std::error::Error::source(&e);
    while let Some(c) = cause {
        text.push_str(&format!(": {c}"));
        cause = c.source();
    }
    if broken(&e) {
        // The connection or the server went away (a restart, a network cut): retryable.
        return StoreError::Unavailable(text);
    }
    StoreError::Backend(text)
}

/// Whether the connection is unusable after `e` (anything but an ordinary SQL error).
fn broken(e: &postgres::Error) -> bool {
    e.as_db_error().is_none_or(|d| matches!(d.severity(), "FATAL" | "PANIC"))
}

/// Splits parameter `key` (one of ours, not libpq's) off a URL: the URL without it, and its value.
pub fn take_param(url: &str, key: &str) -> (String, Option<String>) {
    let Some((base, query)) = url.split_once('?') else { return (url.to_string(), None) };
    let prefix = format!("{key}=");
    let (ours, kept): (Vec<&str>, Vec<&str>) = query.split('&').partition(|kv| kv.starts_with(&prefix));
    let value = ours.last().map(|kv| kv[prefix.len()..].to_string());
    (if kept.is_empty() { base.to_string() } else { format!("{base}?{}", kept.join("&")) }, value)
}

/// Splits the `pool_size` parameter (ours, not libpq's) off a URL.
pub fn split_pool_size(url: &str) -> std::result::Result<(String, usize), String> {
    let Some((base, query)) = url.split_once('?') else { return Ok((url.to_string(), DEFAULT_POOL_SIZE)) };
    let mut size = DEFAULT_POOL_SIZE;
    let mut kept = Vec::new();
    for kv in query.split('&') {
        match kv.strip_prefix("pool_size=") {
            Some(v) => {
                size = v
                    .parse()
                    .ok()
                    .filter(|n| *n > 0)
                    .ok_or_else(|| format!("pool_size={v}: expected a count above 0"))?
            }
            None => kept.push(kv),
        }
    }
    Ok(if kept.is_empty() { (base.to_string(), size) } else { (format!("{base}?{}", kept.join("&")), size) })
}

/// One connection and the statements prepared on it.
pub struct Conn {
    client: Client,
    stmts: HashMap<&'static str, Statement>,
    used: Instant,
}

/// A connection borrowed for one unit of work.
pub struct Session<'a> {
    pub c: &'a mut Client,
    stmts: &'a mut HashMap<&'static str, Statement>,
}

impl Session<'_> {
    fn prep(&mut self, sql: &'static str) -> PgResult<Statement> {
        if let Some(s) = self.stmts.get(sql) {
            return Ok(s.clone());
        }
        let s = self.c.prepare(sql)?;
        self.stmts.insert(sql, s.clone());
        Ok(s)
    }
    pub fn query(&mut self, sql: &'static str, p: Params<'_>) -> PgResult<Vec<Row>> {
        let s = self.prep(sql)?;
        self.c.query(&s, p)
    }
    pub fn query_opt(&mut self, sql: &'static str, p: Params<'_>) -> PgResult<Option<Row>> {
        let s = self.prep(sql)?;
        self.c.query_opt(&s, p)
    }
    pub fn query_one(&mut self, sql: &'static str, p: Params<'_>) -> PgResult<Row> {
        let s = self.prep(sql)?;
        self.c.query_one(&s, p)
    }
    pub fn execute(&mut self, sql: &'static str, p: Params<'_>) -> PgResult<u64> {
        let s = self.prep(sql)?;
        self.c.execute(&s, p)
    }
}

#[derive(Clone, Copy, PartialEq)]
pub enum Mode {
    /// Autocommit reads: retried whole on a new connection.
    Read,
    /// A read-write transaction: retried only if its `BEGIN` failed.
    Write,
}

pub const SNAPSHOT: &str = "BEGIN ISOLATION LEVEL REPEATABLE READ READ ONLY";

impl Conn {
    pub fn session(&mut self) -> Session<'_> {
        Session { c: &mut self.client, stmts: &mut self.stmts }
    }

    /// `(result, whether a connection failure may be retried)`.
    fn attempt<T>(&mut self, mode: Mode, f: &mut dyn FnMut(&mut Session<'_>) -> PgResult<T>) -> (PgResult<T>, bool) {
        if mode == Mode::Write {
            if let Err(e) = self.client.batch_execute("BEGIN") {
                return (Err(e), true);
            }
        }
        let r = f(&mut self.session());
        let r = match (r, mode) {
            (Ok(v), Mode::Write) => self.client.batch_execute("COMMIT").map(|_| v),
            (Err(e), Mode::Write) => {
                let _ = self.client.batch_execute("ROLLBACK");
                Err(e)
            }
            (r, Mode::Read) => r,
        };
        (r, mode == Mode::Read)
    }

    pub fn batch(&mut self, sql: &str) -> PgResult<()> {
        self.client.batch_execute(sql)
    }
}

#[derive(Default)]
struct Slots {
    idle: Vec<Conn>,
    open: usize,
}

pub struct Pool {
    config: Config,
    tls: super::tls::Tls,
    max: usize,
    slots: Mutex<Slots>,
    freed: Condvar,
}

impl Pool {
    pub fn new(config: Config, tls: super::tls::Tls, max: usize) -> Self {
        Pool { config, tls, max, slots: Mutex::default(), freed: Condvar::new() }
    }

    fn lock(&self) -> MutexGuard<'_, Slots> {
        self.slots.locked()
    }

    fn connect(&self) -> Result<Conn> {
        let mut client = self.tls.connect(&self.config).map_err(be)?;
        client.batch_execute("SET synchronous_commit = on").map_err(be)?;
        Ok(Conn { client, stmts: HashMap::new(), used: Instant::now() })
    }

    /// An idle connection that still answers, or a new one; waits while `max` are out.
    pub fn get(&self) -> Result<Conn> {
        let mut slots = self.lock();
        loop {
            if let Some(mut c) = slots.idle.pop() {
                drop(slots);
                let stale =
                    c.used.elapsed() > Duration::from_secs(1) && c.client.is_valid(Duration::from_secs(10)).is_err();
                if !c.client.is_closed() && !stale {
                    return Ok(c);
                }
                self.discard(c);
                slots = self.lock();
                continue;
            }
            if slots.open < self.max {
                slots.open += 1;
                drop(slots);
                return self.connect().inspect_err(|_| self.release_slot());
            }
            slots = self.freed.wait(slots).unwrap_or_else(|e| e.into_inner());
        }
    }

    /// Returns a connection after use (a closed one is dropped).
    pub fn put(&self, mut c: Conn) {
        if c.client.is_closed() {
            return self.discard(c);
        }
        c.used = Instant::now();
        self.lock().idle.push(c);
        self.freed.notify_one();
    }

    pub fn discard(&self, c: Conn) {
        drop(c);
        self.release_slot();
    }

    fn release_slot(&self) {
        self.lock().open -= 1;
        self.freed.notify_one();
    }

    /// Runs `f` on a pooled connection; see [`Mode`] for what is retried.
    pub fn run<T>(&self, mode: Mode, mut f: impl FnMut(&mut Session<'_>) -> PgResult<T>) -> Result<T> {
        let mut retried = false;
        loop {
            let mut conn = self.get()?;
            let (r, retry) = conn.attempt(mode, &mut f);
            match r {
                Ok(v) => {
                    self.put(conn);
                    return Ok(v);
                }
                Err(e) if broken(&e) => {
                    self.discard(conn);
                    if retry && !retried {
                        tracing::warn!(error = %e, "PostgreSQL connection lost; retrying on a new one");
                        retried = true;
                        continue;
                    }
                    return Err(be(e));
                }
                Err(e) => {
                    self.put(conn);
                    return Err(be(e));
                }
            }
        }
    }

    /// Like [`Pool::run`] for work whose own result may carry a store error.
    pub fn run_r<T>(&self, mode: Mode, f: impl FnMut(&mut Session<'_>) -> PgResult<Result<T>>) -> Result<T> {
        self.run(mode, f)?
    }
}

impl Drop for Pool {
    fn drop(&mut self) {
        // A connection's Drop blocks on its runtime: never in the caller's async context.
        let idle = std::mem::take(&mut self.lock().idle);
        let _ = std::thread::spawn(move || drop(idle)).join();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pool_size_is_ours_and_stripped() {
        let u = "postgres://root@127.0.0.1:5432/test";
        assert_eq!(split_pool_size(u).unwrap(), (u.to_string(), DEFAULT_POOL_SIZE));
        assert_eq!(split_pool_size(&format!("{u}?pool_size=4")).unwrap(), (u.to_string(), 4));
        assert_eq!(
            split_pool_size(&format!("{u}?sslmode=disable&pool_size=2")).unwrap(),
            (format!("{u}?sslmode=disable"), 2)
        );
        assert!(split_pool_size(&format!("{u}?pool_size=0")).is_err());
    }
}
