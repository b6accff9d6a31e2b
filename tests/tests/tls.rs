//! TLS on both listeners, over real sockets, with certificates made at test time (rcgen):
//! the Rust client and an HTTPS client reach the server only when they trust its CA, a
//! plain-text client gets nothing, and with `--tls-client-ca` only clients holding a
//! certificate from that CA get in.

use placedb_client::{pb, Client, TlsOptions};
use placedb_tests::{schema, Server};
use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, DnType, IsCa, KeyPair};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio_rustls::rustls::{self, pki_types::pem::PemObject, pki_types::CertificateDer, pki_types::PrivateKeyDer};

/// A CA plus a server certificate (localhost, 127.0.0.1) and a client certificate it
/// signed, written as PEM files into `dir`.
struct Pki {
    ca: PathBuf,
    cert: PathBuf,
    key: PathBuf,
    client_cert: Vec<u8>,
    client_key: Vec<u8>,
}

fn ca(name: &str) -> CertifiedIssuer<'static, KeyPair> {
    let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
    params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    params.distinguished_name.push(DnType::CommonName, name);
    CertifiedIssuer::self_signed(params, KeyPair::generate().unwrap()).unwrap()
}

fn make_pki(dir: &Path, name: &str) -> Pki {
    let issuer = ca(&format!("{name} CA"));
    let server_key = KeyPair::generate().unwrap();
    let server = CertificateParams::new(vec!["localhost".to_string(), "127.0.0.1".to_string()])
        .unwrap()
        .signed_by(&server_key, &issuer)
        .unwrap();
    let client_key = KeyPair::generate().unwrap();
    let mut client_params = CertificateParams::new(vec!["rover-a".to_string()]).unwrap();
    client_params.distinguished_name.push(DnType::CommonName, "rover-a");
    let client = client_params.signed_by(&client_key, &issuer).unwrap();
    let write = |file: &str, text: String| {
        let p = dir.join(format!("{name}-{file}"));
        std::fs::write(&p, text).unwrap();
        p
    };
    Pki {
        ca: write("ca.pem", issuer.pem()),
        cert: write("cert.pem", server.pem()),
        key: write("key.pem", server_key.serialize_pem()),
        client_cert: client.pem().into_bytes(),
        client_key: client_key.serialize_pem().into_bytes(),
    }
}

async fn start(pki: &Pki, mutual: bool) -> Server {
    let (cert, key, ca) = (pki.cert.to_str().unwrap(), pki.key.to_str().unwrap(), pki.ca.to_str().unwrap());
    let mut args = vec!["--tls-cert", cert, "--tls-key", key];
    if mutual {
        args.extend(["--tls-client-ca", ca]);
    }
    Server::start_with(&args).await
}

fn trusting(pki: &Pki) -> TlsOptions {
    TlsOptions { ca_pem: Some(std::fs::read(&pki.ca).unwrap()), domain: Some("localhost".into()), identity: None }
}

/// One HTTP/1.1 GET over TLS; `Err` when the handshake or the exchange fails.
async fn https_get(
    addr: &str,
    pki: &Pki,
    identity: Option<(&[u8], &[u8])>,
    path: &str,
) -> Result<(u16, String), String> {
    let mut roots = rustls::RootCertStore::empty();
    for c in CertificateDer::pem_file_iter(&pki.ca).unwrap() {
        roots.add(c.unwrap()).unwrap();
    }
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let builder = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_root_certificates(roots);
    let mut config = match identity {
        None => builder.with_no_client_auth(),
        Some((cert, key)) => {
            let chain = CertificateDer::pem_slice_iter(cert).collect::<Result<Vec<_>, _>>().unwrap();
            builder.with_client_auth_cert(chain, PrivateKeyDer::from_pem_slice(key).unwrap()).unwrap()
        }
    };
    config.alpn_protocols = vec![b"http/1.1".to_vec()];
    let connector = tokio_rustls::TlsConnector::from(Arc::new(config));
    let tcp = tokio::net::TcpStream::connect(addr).await.map_err(|e| e.to_string())?;
    let name = rustls::pki_types::ServerName::try_from("localhost").unwrap();
    let mut tls = connector.connect(name, tcp).await.map_err(|e| format!("handshake: {e}"))?;
    let head = format!("GET {path} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n");
    tls.write_all(head.as_bytes()).await.map_err(|e| e.to_string())?;
    let mut raw = Vec::new();
    // TLS 1.3 reports a refused client certificate only on the first read.
    tls.read_to_end(&mut raw).await.map_err(|e| format!("read: {e}"))?;
    let text = String::from_utf8_lossy(&raw).into_owned();
    let status = text.split_whitespace().nth(1).and_then(|c| c.parse().ok()).ok_or(format!("no status: {text:?}"))?;
    Ok((status, text))
}

#[tokio::test]
async fn clients_that_trust_the_ca_get_in_over_grpc_and_https_and_plain_text_gets_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let pki = make_pki(dir.path(), "site");
    let server = start(&pki, false).await;

    let client = Client::connect_tls(&server.grpc, &trusting(&pki)).await.expect("TLS connect");
    client.create_map("secure", schema(8, pb::Metric::Cosine)).await.expect("create over TLS");
    let maps = client.list_maps().await.unwrap();
    assert_eq!(maps.iter().map(|m| m.name.as_str()).collect::<Vec<_>>(), ["secure"]);

    let (status, body) = https_get(&server.http, &pki, None, "/v1/maps").await.expect("HTTPS GET");
    assert_eq!(status, 200, "{body}");
    assert!(body.contains("\"secure\""), "{body}");

    // Plain text to the TLS ports: no gRPC answer, no HTTP status line.
    let plain = Client::connect(&server.grpc).await;
    let refused = match plain {
        Err(_) => true,
        Ok(c) => c.list_maps().await.is_err(),
    };
    assert!(refused, "a plain-text gRPC client must not be served");
    let mut tcp = tokio::net::TcpStream::connect(&server.http).await.unwrap();
    tcp.write_all(b"GET /v1/maps HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").await.unwrap();
    let mut raw = Vec::new();
    let _ = tcp.read_to_end(&mut raw).await;
    assert!(!String::from_utf8_lossy(&raw).contains("secure"), "plain HTTP must not reach the API");

    // A client trusting another CA refuses the server's certificate.
    let other = make_pki(dir.path(), "elsewhere");
    assert!(
        Client::connect_tls(&server.grpc, &trusting(&other)).await.is_err() || {
            let c = Client::connect_tls(&server.grpc, &trusting(&other)).await.unwrap();
            c.list_maps().await.is_err()
        }
    );
    assert!(https_get(&server.http, &other, None, "/v1/maps").await.is_err());
}

#[tokio::test]
async fn with_a_client_ca_only_clients_holding_its_certificates_get_in() {
    let dir = tempfile::tempdir().unwrap();
    let pki = make_pki(dir.path(), "fleet");
    let server = start(&pki, true).await;

    let anonymous = Client::connect_tls(&server.grpc, &trusting(&pki)).await;
    let refused = match anonymous {
        Err(_) => true,
        Ok(c) => c.list_maps().await.is_err(),
    };
    assert!(refused, "no client certificate: refused");
    assert!(https_get(&server.http, &pki, None, "/v1/maps").await.is_err(), "HTTPS without a client certificate");

    let rover = TlsOptions { identity: Some((pki.client_cert.clone(), pki.client_key.clone())), ..trusting(&pki) };
    let client = Client::connect_tls(&server.grpc, &rover).await.expect("mutual TLS connect");
    client.create_map("fleet", schema(8, pb::Metric::Cosine)).await.expect("create with a client certificate");
    let ident = Some((pki.client_cert.as_slice(), pki.client_key.as_slice()));
    let (status, body) = https_get(&server.http, &pki, ident, "/v1/maps/fleet").await.expect("mutual HTTPS");
    assert_eq!(status, 200, "{body}");

    // A certificate from another CA is not enough.
    let stranger = make_pki(dir.path(), "stranger");
    let forged =
        TlsOptions { identity: Some((stranger.client_cert.clone(), stranger.client_key.clone())), ..trusting(&pki) };
    let refused = match Client::connect_tls(&server.grpc, &forged).await {
        Err(_) => true,
        Ok(c) => c.list_maps().await.is_err(),
    };
    assert!(refused, "a client certificate from another CA: refused");
}

#[tokio::test]
async fn unreadable_or_mismatched_tls_files_stop_the_start_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let a = make_pki(dir.path(), "a");
    let b = make_pki(dir.path(), "b");
    let missing = dir.path().join("missing-key.pem");
    let cases: [(&Path, &Path, &str); 3] = [
        (&a.cert, &missing, "missing-key.pem"),
        (&a.ca, &a.cert, "--tls-key"),
        (&a.cert, &b.key, "do not make a usable pair"),
    ];
    for (cert, key, expect) in cases {
        let out = tokio::process::Command::new(placedb_tests::binary())
            .args(["serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--data-dir"])
            .arg(dir.path().join("data"))
            .arg("--tls-cert")
            .arg(cert)
            .arg("--tls-key")
            .arg(key)
            .output()
            .await
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "started with cert {cert:?} key {key:?}");
        assert!(stderr.contains(expect), "expected {expect:?} in: {stderr}");
        assert!(!String::from_utf8_lossy(&out.stdout).contains("listening"), "nothing may listen");
    }
}
