//! Named DICOMweb servers (`--pacs NAME=URL [OPTION=VALUE …]`).
//!
//! One flag value (or one `;`-separated entry of `CARDIOFUSE_PACS`) names a
//! server and its base URL, then space-separated options:
//!
//! | option | meaning | default |
//! |---|---|---|
//! | `profile=generic\|orthanc\|dcm4chee` | how the base URL becomes the DICOMweb root | `generic` |
//! | `aet=AE` | dcm4chee-arc archive AE title | `DCM4CHEE` |
//! | `auth=none\|basic\|bearer` | HTTP authentication | `none` |
//! | `user=NAME` | basic-auth user | — |
//! | `secret-file=PATH` / `secret-env=VAR` | where the password or token is read | — |
//! | `connect-timeout-ms=N` | TCP/TLS connect limit | 5000 |
//! | `timeout-ms=N` | longest wait for the next bytes of a response | 30000 |
//! | `retries=N` | extra attempts after a transient failure | 2 |
//!
//! The secret itself never appears on the command line, in the log or in
//! `Debug` output ([`Secret`]).

use std::fmt;
use std::path::PathBuf;
use std::time::Duration;

/// A password or bearer token. `Debug` and `Display` print `***`.
#[derive(Clone, PartialEq, Eq)]
pub struct Secret(String);

impl Secret {
    /// Wraps a secret value.
    pub fn new(value: impl Into<String>) -> Self {
        Secret(value.into())
    }

    /// The value, for the one place that puts it in an `Authorization` header.
    pub fn expose(&self) -> &str {
        &self.0
    }
}

impl fmt::Debug for Secret {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Secret(***)")
    }
}

impl fmt::Display for Secret {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("***")
    }
}

/// How a configured base URL maps to the DICOMweb root (archives mount it differently).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PacsProfile {
    /// The URL is the DICOMweb root itself.
    Generic,
    /// Orthanc with its DICOMweb plugin: `<url>/dicom-web`.
    Orthanc,
    /// dcm4chee-arc: `<url>/dcm4chee-arc/aets/<AET>/rs`.
    Dcm4chee {
        /// Archive AE title.
        aet: String,
    },
}

/// Where the secret of an authenticated server comes from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SecretSource {
    /// Read from this file (trailing newline removed).
    File(PathBuf),
    /// Read from this environment variable.
    Env(String),
}

/// HTTP authentication towards one server.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PacsAuth {
    /// No `Authorization` header.
    None,
    /// `Authorization: Basic`.
    Basic {
        /// User name.
        user: String,
        /// Password.
        password: Secret,
    },
    /// `Authorization: Bearer`.
    Bearer {
        /// Token.
        token: Secret,
    },
}

/// One named DICOMweb server.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PacsEndpoint {
    /// The name requests use (`"source": {"pacs": NAME}`).
    pub name: String,
    /// The DICOMweb root, without a trailing slash (`…/studies` is appended).
    pub root: String,
    /// Authentication.
    pub auth: PacsAuth,
    /// Connect limit.
    pub connect_timeout: Duration,
    /// Longest wait for the next bytes of a response (a stalled archive fails here).
    pub read_timeout: Duration,
    /// Extra attempts after a transient failure (connection refused, 5xx, stall, truncation).
    pub retries: u32,
}

/// A `--pacs` value that cannot be used; the message says which part.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("--pacs `{name}`: {detail}")]
pub struct PacsConfigError {
    /// The server name (or the whole value when there is no name).
    pub name: String,
    /// What to change.
    pub detail: String,
}

/// Parses one `NAME=URL [OPTION=VALUE …]` value, reading the secret through `read_secret`.
///
/// # Errors
/// [`PacsConfigError`] naming the option to change (the secret's value is never quoted).
pub fn parse_endpoint(
    value: &str,
    read_secret: &dyn Fn(&SecretSource) -> Result<String, String>,
) -> Result<PacsEndpoint, PacsConfigError> {
    let mut words = value.split_whitespace();
    let head = words.next().unwrap_or_default();
    let err = |name: &str, detail: String| PacsConfigError {
        name: name.to_owned(),
        detail,
    };
    let (name, url) = head
        .split_once('=')
        .ok_or_else(|| err(head, "expected NAME=URL".into()))?;
    if name.is_empty()
        || !name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
    {
        return Err(err(
            name,
            "the name must be letters, digits, `-` or `_`".into(),
        ));
    }
    let url = url.trim_end_matches('/');
    let host = url
        .strip_prefix("http://")
        .or_else(|| url.strip_prefix("https://"));
    if host.is_none_or(|h| h.is_empty() || h.starts_with('/')) {
        return Err(err(
            name,
            "the URL must start with http:// or https://".into(),
        ));
    }
    let mut profile = "generic".to_owned();
    let mut aet = "DCM4CHEE".to_owned();
    let mut auth = "none".to_owned();
    let mut user = None;
    let mut secret = None;
    let mut connect_ms = 5_000u64;
    let mut read_ms = 30_000u64;
    let mut retries = 2u32;
    for word in words {
        let (key, v) = word
            .split_once('=')
            .ok_or_else(|| err(name, format!("option `{word}` is not KEY=VALUE")))?;
        let number = |what: &str| {
            v.parse::<u64>()
                .map_err(|_| err(name, format!("{what} must be a whole number, not `{v}`")))
        };
        match key {
            "profile" => profile = v.to_owned(),
            "aet" => aet = v.to_owned(),
            "auth" => auth = v.to_owned(),
            "user" => user = Some(v.to_owned()),
            "secret-file" => secret = Some(SecretSource::File(PathBuf::from(v))),
            "secret-env" => secret = Some(SecretSource::Env(v.to_owned())),
            "connect-timeout-ms" => connect_ms = number(key)?,
            "timeout-ms" => read_ms = number(key)?,
            "retries" => retries = number(key)?.min(10) as u32,
            other => {
                return Err(err(
                    name,
                    format!("unknown option `{other}` (profile, aet, auth, user, secret-file, secret-env, connect-timeout-ms, timeout-ms, retries)"),
                ))
            }
        }
    }
    if connect_ms == 0 || read_ms == 0 {
        return Err(err(name, "timeouts must be positive".into()));
    }
    let profile = match profile.as_str() {
        "generic" => PacsProfile::Generic,
        "orthanc" => PacsProfile::Orthanc,
        "dcm4chee" => PacsProfile::Dcm4chee { aet },
        other => {
            return Err(err(
                name,
                format!("profile `{other}` is not generic, orthanc or dcm4chee"),
            ))
        }
    };
    let load = |secret: Option<SecretSource>| -> Result<Secret, PacsConfigError> {
        let source = secret.ok_or_else(|| {
            err(
                name,
                format!("auth={auth} needs secret-file=PATH or secret-env=VAR"),
            )
        })?;
        let value = read_secret(&source).map_err(|why| err(name, why))?;
        let value = value.trim_end_matches(['\r', '\n']).to_owned();
        if value.is_empty() {
            return Err(err(name, "the secret is empty".into()));
        }
        Ok(Secret(value))
    };
    let auth = match auth.as_str() {
        "none" => PacsAuth::None,
        "basic" => PacsAuth::Basic {
            user: user.ok_or_else(|| err(name, "auth=basic needs user=NAME".into()))?,
            password: load(secret)?,
        },
        "bearer" => PacsAuth::Bearer {
            token: load(secret)?,
        },
        other => {
            return Err(err(
                name,
                format!("auth `{other}` is not none, basic or bearer"),
            ))
        }
    };
    let root = match &profile {
        PacsProfile::Generic => url.to_owned(),
        PacsProfile::Orthanc => format!("{url}/dicom-web"),
        PacsProfile::Dcm4chee { aet } => format!("{url}/dcm4chee-arc/aets/{aet}/rs"),
    };
    Ok(PacsEndpoint {
        name: name.to_owned(),
        root,
        auth,
        connect_timeout: Duration::from_millis(connect_ms),
        read_timeout: Duration::from_millis(read_ms),
        retries,
    })
}

/// Reads a secret from its file or environment variable; the error names the
/// source, never the value.
///
/// # Errors
/// A message saying which file or variable could not be read.
pub fn read_secret(source: &SecretSource) -> Result<String, String> {
    match source {
        SecretSource::File(path) => std::fs::read_to_string(path)
            .map_err(|e| format!("cannot read secret-file {}: {e}", path.display())),
        SecretSource::Env(var) => {
            std::env::var(var).map_err(|_| format!("secret-env {var} is not set"))
        }
    }
}

/// Parses every value, refusing duplicate names.
///
/// # Errors
/// The first [`PacsConfigError`].
pub fn parse_endpoints(values: &[String]) -> Result<Vec<PacsEndpoint>, PacsConfigError> {
    let mut out: Vec<PacsEndpoint> = Vec::new();
    for v in values.iter().filter(|v| !v.trim().is_empty()) {
        let e = parse_endpoint(v, &read_secret)?;
        if out.iter().any(|o| o.name == e.name) {
            return Err(PacsConfigError {
                name: e.name,
                detail: "configured twice".into(),
            });
        }
        out.push(e);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn no_secret(_: &SecretSource) -> Result<String, String> {
        Err("no secret expected".into())
    }

    #[test]
    fn orthanc_and_dcm4chee_profiles_give_their_dicomweb_roots() {
        let o = parse_endpoint("main=http://pacs:8042/ profile=orthanc", &no_secret).unwrap();
        assert_eq!(o.root, "http://pacs:8042/dicom-web");
        assert_eq!(o.auth, PacsAuth::None);
        let d =
            parse_endpoint("arc=https://arc:8443 profile=dcm4chee aet=ARC1", &no_secret).unwrap();
        assert_eq!(d.root, "https://arc:8443/dcm4chee-arc/aets/ARC1/rs");
        let g = parse_endpoint("g=http://h/wado/rs", &no_secret).unwrap();
        assert_eq!(g.root, "http://h/wado/rs");
        assert_eq!(g.retries, 2);
    }

    #[test]
    fn secret_is_read_from_its_source_and_never_printed() {
        let read = |s: &SecretSource| match s {
            SecretSource::Env(v) if v == "TOKEN_VAR" => Ok("s3cr3t-value\n".to_owned()),
            _ => Err("unexpected".to_owned()),
        };
        let e = parse_endpoint(
            "p=http://h auth=bearer secret-env=TOKEN_VAR timeout-ms=1500 retries=4",
            &read,
        )
        .unwrap();
        assert_eq!(
            e.auth,
            PacsAuth::Bearer {
                token: Secret::new("s3cr3t-value")
            }
        );
        assert_eq!(e.read_timeout, Duration::from_millis(1500));
        assert_eq!(e.retries, 4);
        let shown = format!("{e:?} {e:#?}");
        assert!(!shown.contains("s3cr3t"), "{shown}");
    }

    #[test]
    fn basic_auth_reads_a_file_and_needs_a_user() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("pw");
        std::fs::write(&path, "hunter2\n").unwrap();
        let v = format!(
            "p=http://h auth=basic user=orthanc secret-file={}",
            path.display()
        );
        let e = parse_endpoints(&[v]).unwrap();
        match &e[0].auth {
            PacsAuth::Basic { user, password } => {
                assert_eq!(user, "orthanc");
                assert_eq!(password.expose(), "hunter2");
            }
            other => panic!("{other:?}"),
        }
        let missing_user = format!("p=http://h auth=basic secret-file={}", path.display());
        assert!(parse_endpoints(&[missing_user]).is_err());
        let missing_secret = parse_endpoint("p=http://h auth=bearer", &no_secret).unwrap_err();
        assert!(
            missing_secret.detail.contains("secret-file"),
            "{missing_secret}"
        );
    }

    #[test]
    fn malformed_values_are_refused_with_the_part_to_change() {
        for bad in [
            "nourl",
            "=http://h",
            "p=ftp://h",
            "p=http://",
            "p=http://h profile=conquest",
            "p=http://h auth=digest",
            "p=http://h timeout-ms=soon",
            "p=http://h timeout-ms=0",
            "p=http://h colour=blue",
        ] {
            assert!(parse_endpoint(bad, &no_secret).is_err(), "{bad}");
        }
        let twice = parse_endpoints(&["a=http://h".into(), "a=http://i".into()]).unwrap_err();
        assert!(twice.detail.contains("twice"));
    }
}
