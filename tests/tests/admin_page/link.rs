//! The admin page's link-use card: bytes per robot on Localize streams, as the map's
//! stats count them, kept current while the page is open.

use super::*;

/// One Localize stream sending `n` keyframes of `robot`, each with 40 LiDAR keypoints.
async fn localize(c: &Client, robot: &str, n: usize, rng: &mut StdRng) {
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut answers = c.localize(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap();
    for i in 0..n {
        let mut kf = random_place(rng, 8, robot, i as i64 + 1);
        kf.vision = None;
        let query = pb::QueryRequest { map: "link".into(), ..Default::default() };
        tx.send(pb::LocalizeRequest {
            keyframe: Some(kf),
            query: Some(query),
            add: true,
            locals: vec![],
            ..Default::default()
        })
        .await
        .unwrap();
        answers.message().await.unwrap().expect("an answer");
    }
}

async fn robot_bytes(s: &Server) -> Value {
    let (status, v) = s.http_json("GET", "/v1/maps/link/stats", None).await;
    assert_eq!(status, 200, "{v}");
    v["robot_bytes"].clone()
}

/// The card's rows as the page shows them: robot → [global, local, other, sent].
const ROWS: &str = "JSON.stringify(Object.fromEntries([...document.querySelectorAll('#link tbody tr')]\
    .map((r) => [r.dataset.robot, [...r.cells].slice(1).map((c) => c.innerText)])))";

fn shown(v: &Value) -> String {
    let fmt = |n: u64| -> String {
        if n < 1024 {
            return format!("{n} B");
        }
        let (mut x, mut i) = (n as f64 / 1024.0, 0);
        let units = ["KB", "MB", "GB", "TB"];
        while x >= 1024.0 && i < units.len() - 1 {
            x /= 1024.0;
            i += 1;
        }
        if x < 10.0 {
            format!("{x:.1} {}", units[i])
        } else {
            format!("{x:.0} {}", units[i])
        }
    };
    let rows: serde_json::Map<String, Value> = v
        .as_object()
        .unwrap()
        .iter()
        .map(|(robot, b)| {
            let cells: Vec<Value> = ["received_global", "received_local", "received_other", "sent"]
                .iter()
                .map(|k| Value::String(fmt(b[k].as_u64().unwrap())))
                .collect();
            (robot.clone(), Value::Array(cells))
        })
        .collect();
    Value::Object(rows).to_string()
}

#[tokio::test]
async fn the_page_shows_each_robots_link_use_and_keeps_it_current() {
    let Some(bin) = chromium() else { return };
    let s = Server::start().await;
    let c = s.client().await;
    c.create_map("link", schema(8, pb::Metric::L2)).await.unwrap();
    let mut rng = StdRng::seed_from_u64(25);
    // No Localize traffic yet: no card.
    let mut b = Browser::open(&bin, &format!("http://{}/#map=link", s.http)).await;
    b.wait_for("the map", "document.getElementById('map-name').innerText === 'link'").await;
    assert_eq!(b.eval("document.getElementById('link-card').hidden").await, true);
    localize(&c, "rover-a", 3, &mut rng).await;
    localize(&c, "rover-b", 1, &mut rng).await;
    let counted = robot_bytes(&s).await;
    for robot in ["rover-a", "rover-b"] {
        let b = &counted[robot];
        assert!(b["received_global"].as_u64() > Some(0) && b["sent"].as_u64() > Some(0), "{robot}: {counted}");
    }
    let want = shown(&counted);
    let got = b
        .wait_for("both robots' bytes", &format!("(() => {{ const r = {ROWS}; return r === {want:?} && r; }})()"))
        .await;
    assert_eq!(got.as_str().unwrap(), want);
    // More traffic while the page is open: the card follows without a reload.
    localize(&c, "rover-b", 4, &mut rng).await;
    let want = shown(&robot_bytes(&s).await);
    b.wait_for("rover-b's new bytes", &format!("{ROWS} === {want:?}")).await;
    b.close().await;
}
