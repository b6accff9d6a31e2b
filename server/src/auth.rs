//! Identities and tokens. Robots are registered per map; each gets a token shown once.
//! Only a SHA-256 of the token's secret is stored, and secrets are compared in constant
//! time. With no admin token configured, auth is off (local use) and the server says so.
//!
//! Robot token layout: `pdb1_<hex map>_<hex robot id>_<hex secret>` — the identity is
//! readable so the server can find the one record to compare against.

use rand::RngCore;
use sha2::{Digest, Sha256};

/// Who is calling.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Identity {
    /// Auth is off: everything is allowed.
    Open,
    Admin,
    Robot {
        map: String,
        robot_id: String,
    },
}

/// Why a call is refused.
#[derive(Debug, PartialEq, Eq, thiserror::Error)]
pub enum AuthError {
    #[error("{0}")]
    Unauthenticated(String),
    #[error("{0}")]
    PermissionDenied(String),
}

pub fn hash(secret: &[u8]) -> [u8; 32] {
    Sha256::digest(secret).into()
}

/// Equality whose time does not depend on where the inputs differ.
pub fn constant_time_eq(a: &[u8; 32], b: &[u8; 32]) -> bool {
    a.iter().zip(b.iter()).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn unhex(s: &str) -> Option<Vec<u8>> {
    if !s.len().is_multiple_of(2) {
        return None;
    }
    (0..s.len()).step_by(2).map(|i| u8::from_str_radix(s.get(i..i + 2)?, 16).ok()).collect()
}

/// A fresh robot token and the hash of its secret (what the store keeps).
pub fn new_robot_token(map: &str, robot_id: &str) -> (String, [u8; 32]) {
    let mut secret = [0u8; 24];
    rand::rng().fill_bytes(&mut secret);
    let token = format!("pdb1_{}_{}_{}", hex(map.as_bytes()), hex(robot_id.as_bytes()), hex(&secret));
    (token, hash(&secret))
}

/// The parts of a robot token: (map, robot id, secret).
pub fn parse_robot_token(token: &str) -> Option<(String, String, Vec<u8>)> {
    let mut parts = token.strip_prefix("pdb1_")?.split('_');
    let (map, robot, secret) = (parts.next()?, parts.next()?, parts.next()?);
    if parts.next().is_some() {
        return None;
    }
    Some((String::from_utf8(unhex(map)?).ok()?, String::from_utf8(unhex(robot)?).ok()?, unhex(secret)?))
}

/// The bearer token of an `authorization` header value.
pub fn bearer(header: Option<&str>) -> Result<&str, AuthError> {
    let h = header.ok_or_else(|| AuthError::Unauthenticated("missing authorization: Bearer <token>".into()))?;
    h.strip_prefix("Bearer ")
        .map(str::trim)
        .filter(|t| !t.is_empty())
        .ok_or_else(|| AuthError::Unauthenticated("authorization must be \"Bearer <token>\"".into()))
}

impl Identity {
    pub fn require_admin(&self) -> Result<(), AuthError> {
        match self {
            Identity::Open | Identity::Admin => Ok(()),
            Identity::Robot { .. } => Err(AuthError::PermissionDenied("this needs the admin token".into())),
        }
    }

    /// May read `map`.
    pub fn require_map(&self, map: &str) -> Result<(), AuthError> {
        match self {
            Identity::Robot { map: own, .. } if own != map => {
                Err(AuthError::PermissionDenied(format!("this robot token is for map {own:?}, not {map:?}")))
            }
            _ => Ok(()),
        }
    }

    /// May write places of `robot_id` into `map`; `field` names the place in the request.
    pub fn require_writer(&self, map: &str, robot_id: &str, field: &str) -> Result<(), AuthError> {
        self.require_map(map)?;
        match self {
            Identity::Robot { robot_id: own, .. } if own != robot_id => Err(AuthError::PermissionDenied(format!(
                "{field}: robot {own:?} may not write places of robot {robot_id:?}"
            ))),
            _ => Ok(()),
        }
    }

    /// The robot whose places this identity may touch, or `None` for any.
    pub fn owner(&self) -> Option<&str> {
        match self {
            Identity::Robot { robot_id, .. } => Some(robot_id),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn robot_tokens_round_trip_and_only_their_secret_is_hashed() {
        let (token, h) = new_robot_token("etna_1.a", "rover_a/1");
        let (map, robot, secret) = parse_robot_token(&token).unwrap();
        assert_eq!((map.as_str(), robot.as_str()), ("etna_1.a", "rover_a/1"));
        assert!(constant_time_eq(&hash(&secret), &h));
        let (other, _) = new_robot_token("etna_1.a", "rover_a/1");
        assert_ne!(token, other, "tokens are random");
        assert!(parse_robot_token("pdb1_zz_00_00").is_none());
        assert!(parse_robot_token("Bearer x").is_none());
    }

    #[test]
    fn permissions() {
        let r = Identity::Robot { map: "m".into(), robot_id: "a".into() };
        assert!(r.require_map("m").is_ok());
        assert!(r.require_map("n").is_err());
        assert!(r.require_writer("m", "a", "places[0]").is_ok());
        assert!(
            matches!(r.require_writer("m", "b", "places[0]"), Err(AuthError::PermissionDenied(m)) if m.contains("places[0]"))
        );
        assert!(r.require_admin().is_err());
        assert!(Identity::Admin.require_writer("x", "y", "p").is_ok());
        assert_eq!(bearer(Some("Bearer abc")), Ok("abc"));
        assert!(matches!(bearer(None), Err(AuthError::Unauthenticated(_))));
        assert!(matches!(bearer(Some("Basic abc")), Err(AuthError::Unauthenticated(_))));
    }
}
