//! Unit tests of `config.rs`.
use super::*;

#[test]
fn flags_beat_file_and_file_beats_defaults() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("placedb.toml");
    std::fs::write(&path, "data_dir = \"/srv/placedb\"\nhttp_addr = \"0.0.0.0:9000\"\n[limits]\nmax_k = 50\n").unwrap();
    let over = Overrides { http_addr: Some("127.0.0.1:0".parse().unwrap()), ..Overrides::default() };
    let c = Config::load(Some(&path), &over).unwrap();
    assert_eq!(c.data_dir, PathBuf::from("/srv/placedb"));
    assert_eq!(c.http_addr, "127.0.0.1:0".parse().unwrap());
    assert_eq!(c.grpc_addr, Config::default().grpc_addr);
    assert_eq!(c.limits.max_k, 50);
}

#[test]
fn unknown_keys_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("placedb.toml");
    std::fs::write(&path, "data_dri = \"x\"\n").unwrap();
    let e = Config::load(Some(&path), &Overrides::default()).unwrap_err();
    assert!(e.to_string().contains("data_dri"), "{e}");
}

#[test]
fn store_and_retention_come_from_file_and_flags() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("placedb.toml");
    std::fs::write(&path, "store = \"sled\"\nretain_events = 10\nretain_days = 0.5\n").unwrap();
    let c = Config::load(Some(&path), &Overrides::default()).unwrap();
    assert_eq!((c.store, c.retain_events, c.retain_days), (crate::store::Backend::Sled, 10, 0.5));
    let over = Overrides { store: Some("redb".into()), ..Overrides::default() };
    assert_eq!(Config::load(Some(&path), &over).unwrap().store, crate::store::Backend::Redb);
    assert_eq!(Config::load(None, &Overrides::default()).unwrap().store, crate::store::Backend::Redb);
    let bad = Overrides { store: Some("rocksdb".into()), ..Overrides::default() };
    let e = Config::load(None, &bad).unwrap_err().to_string();
    assert!(e.contains("rocksdb") && e.contains("redb"), "{e}");
}

#[test]
fn debug_output_redacts_the_admin_token() {
    let token = "s3cret-admin-token-0123456789";
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("placedb.toml");
    std::fs::write(&path, format!("[auth]\nadmin_token = \"{token}\"\n")).unwrap();
    let over = Overrides { admin_token: Some(token.into()), ..Overrides::default() };
    let c = Config::load(Some(&path), &over).unwrap();
    assert_eq!(c.admin_token.as_ref().map(|t| t.expose()), Some(token));
    let fc: FileConfig = toml::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    for text in [format!("{c:?}"), format!("{over:?}"), format!("{fc:?}")] {
        assert!(!text.contains(token), "{text}");
        assert!(text.contains("admin_token: Some(\"***\")"), "{text}");
    }
    assert!(!format!("{c:#?}").contains(token));
    assert!(format!("{:?}", Config::default()).contains("admin_token: None"));
}

#[test]
fn the_shipped_example_file_loads_with_the_token_its_unit_provides() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/placedb.toml");
    let token = Overrides { admin_token: Some("a-token-of-16-chars-or-more".into()), ..Overrides::default() };
    Config::load(Some(&path), &token).unwrap();
}

#[test]
fn tls_files_come_in_pairs_and_flags_beat_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("placedb.toml");
    std::fs::write(&path, "[tls]\ncert = \"/etc/a.pem\"\nkey = \"/etc/a.key\"\n").unwrap();
    let c = Config::load(Some(&path), &Overrides::default()).unwrap();
    assert_eq!(c.tls, Some(TlsFiles { cert: "/etc/a.pem".into(), key: "/etc/a.key".into(), client_ca: None }));
    let over =
        Overrides { tls_cert: Some("/b.pem".into()), tls_client_ca: Some("/ca.pem".into()), ..Overrides::default() };
    let t = Config::load(Some(&path), &over).unwrap().tls.unwrap();
    assert_eq!((t.cert, t.key, t.client_ca), ("/b.pem".into(), "/etc/a.key".into(), Some("/ca.pem".into())));
    let half = Overrides { tls_cert: Some("/b.pem".into()), ..Overrides::default() };
    let e = Config::load(None, &half).unwrap_err().to_string();
    assert!(e.contains("--tls-key"), "{e}");
    let ca_only = Overrides { tls_client_ca: Some("/ca.pem".into()), ..Overrides::default() };
    let e = Config::load(None, &ca_only).unwrap_err().to_string();
    assert!(e.contains("--tls-cert"), "{e}");
    assert_eq!(Config::load(None, &Overrides::default()).unwrap().tls, None);
}

#[test]
fn a_non_loopback_address_with_auth_off_is_refused_unless_allowed() {
    let exposed = Overrides { grpc_addr: Some("0.0.0.0:50051".parse().unwrap()), ..Overrides::default() };
    let e = Config::load(None, &exposed).unwrap_err().to_string();
    assert!(
        e.contains("0.0.0.0:50051") && e.contains("PLACEDB_ADMIN_TOKEN") && e.contains("--allow-unauthenticated"),
        "{e}"
    );
    let allowed = Overrides { allow_unauthenticated: true, ..exposed };
    assert!(Config::load(None, &allowed).unwrap().allow_unauthenticated);
    assert!(Config::load(None, &Overrides::default()).is_ok(), "loopback with auth off is fine");
}
