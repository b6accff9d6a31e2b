//! TLS to PostgreSQL (rustls with ring, as the listeners). `sslmode=require` in the store
//! URL encrypts the connection; as in libpq, the server's certificate is then not
//! checked unless a CA is given. `ssl_ca=FILE` (a parameter of ours, stripped before the
//! URL reaches the driver) checks the certificate chain and the host name against the
//! PEM certificates in FILE, like libpq's `verify-full`.

use postgres::config::SslMode;
use postgres::{Client, Config, NoTls};
use std::path::Path;
use std::sync::Arc;
use tokio_postgres_rustls::MakeRustlsConnect;
use tokio_rustls::rustls::{
    self,
    client::danger::{HandshakeSignatureValid, ServerCertVerified, ServerCertVerifier},
    crypto::CryptoProvider,
    pki_types::{pem::PemObject, CertificateDer, ServerName, UnixTime},
    DigitallySignedStruct, SignatureScheme,
};

/// How a node connects: plain, or TLS with the given settings.
#[derive(Clone)]
pub enum Tls {
    Plain,
    Rustls(MakeRustlsConnect),
}

impl Tls {
    /// What `config` (its `sslmode`) and `ca` ask for. `ca` implies `sslmode=require`.
    pub fn for_url(config: &mut Config, ca: Option<&Path>) -> Result<Tls, String> {
        if ca.is_none() && config.get_ssl_mode() != SslMode::Require {
            return Ok(Tls::Plain);
        }
        config.ssl_mode(SslMode::Require);
        #[allow(deprecated)]
        let provider = Arc::new(rustls::crypto::ring::default_provider());
        let builder = rustls::ClientConfig::builder_with_provider(provider.clone())
            .with_safe_default_protocol_versions()
            .map_err(|e| format!("TLS to PostgreSQL: {e}"))?;
        let client = match ca {
            Some(path) => {
                let mut roots = rustls::RootCertStore::empty();
                let certs = CertificateDer::pem_file_iter(path)
                    .map_err(|e| format!("ssl_ca={}: {e}", path.display()))?
                    .collect::<Result<Vec<_>, _>>()
                    .map_err(|e| format!("ssl_ca={}: {e}", path.display()))?;
                if certs.is_empty() {
                    return Err(format!("ssl_ca={}: no PEM certificates in it", path.display()));
                }
                for c in certs {
                    roots.add(c).map_err(|e| format!("ssl_ca={}: {e}", path.display()))?;
                }
                builder.with_root_certificates(roots).with_no_client_auth()
            }
            None => builder
                .dangerous()
                .with_custom_certificate_verifier(Arc::new(EncryptOnly(provider)))
                .with_no_client_auth(),
        };
        Ok(Tls::Rustls(MakeRustlsConnect::new(client)))
    }

    pub fn connect(&self, config: &Config) -> Result<Client, postgres::Error> {
        match self {
            Tls::Plain => config.connect(NoTls),
            Tls::Rustls(tls) => config.connect(tls.clone()),
        }
    }
}

/// `sslmode=require` without a CA: the handshake's signatures are checked (so the
/// connection is really encrypted to whoever holds the key), the certificate is not.
#[derive(Debug)]
struct EncryptOnly(Arc<CryptoProvider>);

impl ServerCertVerifier for EncryptOnly {
    fn verify_server_cert(
        &self,
        _end_entity: &CertificateDer<'_>,
        _intermediates: &[CertificateDer<'_>],
        _server_name: &ServerName<'_>,
        _ocsp: &[u8],
        _now: UnixTime,
    ) -> Result<ServerCertVerified, rustls::Error> {
        Ok(ServerCertVerified::assertion())
    }
    fn verify_tls12_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &DigitallySignedStruct,
    ) -> Result<HandshakeSignatureValid, rustls::Error> {
        rustls::crypto::verify_tls12_signature(message, cert, dss, &self.0.signature_verification_algorithms)
    }
    fn verify_tls13_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &DigitallySignedStruct,
    ) -> Result<HandshakeSignatureValid, rustls::Error> {
        rustls::crypto::verify_tls13_signature(message, cert, dss, &self.0.signature_verification_algorithms)
    }
    fn supported_verify_schemes(&self) -> Vec<SignatureScheme> {
        self.0.signature_verification_algorithms.supported_schemes()
    }
}
