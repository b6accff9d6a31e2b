//! TLS for both listeners: the PEM files become one rustls configuration (ring
//! provider), with an acceptor per listener; `net.rs` runs the handshakes.

use crate::config::TlsFiles;
use std::sync::Arc;
use tokio_rustls::rustls::{self, pki_types::pem::PemObject, pki_types::CertificateDer, pki_types::PrivateKeyDer};
use tokio_rustls::TlsAcceptor;

/// The server TLS settings built from the PEM files, one per listener (they differ only
/// in ALPN: gRPC speaks h2 alone, REST h2 or HTTP/1.1).
pub struct Tls {
    pub grpc: TlsAcceptor,
    pub http: TlsAcceptor,
    /// Whether clients must present a certificate.
    pub mutual: bool,
}

/// Reads and checks the files; every error names the file and what is wrong with it.
pub fn load(files: &TlsFiles) -> Result<Tls, String> {
    let certs = read_certs(&files.cert, "--tls-cert")?;
    let key = PrivateKeyDer::from_pem_file(&files.key).map_err(|e| {
        format!("--tls-key {}: no usable PEM private key (PKCS#8, PKCS#1 or SEC1): {e}", files.key.display())
    })?;
    // ring, not aws-lc-rs (which needs cmake and a long C build). rustls deprecates ring's
    // provider only for lacking post-quantum key exchange; clients then agree on X25519.
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let builder = rustls::ServerConfig::builder_with_provider(provider.clone())
        .with_safe_default_protocol_versions()
        .map_err(|e| format!("TLS: {e}"))?;
    let builder = match &files.client_ca {
        None => builder.with_no_client_auth(),
        Some(path) => {
            let mut roots = rustls::RootCertStore::empty();
            for c in read_certs(path, "--tls-client-ca")? {
                roots.add(c).map_err(|e| format!("--tls-client-ca {}: {e}", path.display()))?;
            }
            let verifier = rustls::server::WebPkiClientVerifier::builder_with_provider(Arc::new(roots), provider)
                .build()
                .map_err(|e| format!("--tls-client-ca {}: {e}", path.display()))?;
            builder.with_client_cert_verifier(verifier)
        }
    };
    let mut config = builder.with_single_cert(certs, key).map_err(|e| {
        format!(
            "--tls-cert {} and --tls-key {} do not make a usable pair: {e}",
            files.cert.display(),
            files.key.display()
        )
    })?;
    let mut with_alpn = |protocols: &[&[u8]]| {
        config.alpn_protocols = protocols.iter().map(|p| p.to_vec()).collect();
        TlsAcceptor::from(Arc::new(config.clone()))
    };
    let grpc = with_alpn(&[b"h2"]);
    let http = with_alpn(&[b"h2", b"http/1.1"]);
    Ok(Tls { grpc, http, mutual: files.client_ca.is_some() })
}

fn read_certs(path: &std::path::Path, flag: &str) -> Result<Vec<CertificateDer<'static>>, String> {
    let certs = CertificateDer::pem_file_iter(path)
        .and_then(|it| it.collect::<Result<Vec<_>, _>>())
        .map_err(|e| format!("{flag} {}: {e}", path.display()))?;
    if certs.is_empty() {
        return Err(format!("{flag} {}: no PEM certificate in the file", path.display()));
    }
    Ok(certs)
}
