//! An acknowledged `AddPlaces` survives `kill -9`. Runs as a loop: write batches, kill
//! the server mid-stream, restart on the same directory, check every acknowledged place
//! byte for byte and searchable, and the batch in flight all-or-nothing.
//! Runs on every embedded backend. `PLACEDB_DURABILITY_CYCLES` sets the number of cycles
//! (default 3; the torture runs in the closing notes of issues #2 and #10 used 50+).

use placedb_tests::torture::kill9_torture;

fn cycles() -> u64 {
    std::env::var("PLACEDB_DURABILITY_CYCLES").ok().and_then(|v| v.parse().ok()).unwrap_or(3)
}

#[tokio::test]
async fn acknowledged_writes_survive_kill_9_on_redb() {
    kill9_torture(&["--store", "redb"], cycles()).await;
}

#[tokio::test]
async fn acknowledged_writes_survive_kill_9_on_sled() {
    kill9_torture(&["--store", "sled"], cycles()).await;
}
