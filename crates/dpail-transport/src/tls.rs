//! TLS for the learner's gRPC port (rustls, through tonic): the learner serves with a
//! certificate and key, and its clients (actors, `dpail status`, the evaluation reporter) trust
//! a CA certificate and check the learner's name against it. Loopback may stay plaintext; a
//! learner serving other hosts needs TLS and a bearer token ([`crate::auth`]).

use std::path::{Path, PathBuf};

use tonic::transport::{
    Certificate, Channel, ClientTlsConfig, Endpoint, Identity, ServerTlsConfig,
};

/// Why TLS could not be set up or a connection made.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    #[error("reading {what} {path}: {source}")]
    Read {
        what: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The files read but do not make a TLS configuration (not PEM, key does not match, …).
    #[error("TLS configuration: {0}")]
    Config(#[source] tonic::transport::Error),
    #[error("{0} is not a valid address to connect to: {1}")]
    Address(String, #[source] tonic::transport::Error),
}

fn read(what: &'static str, path: &Path) -> Result<Vec<u8>, TlsError> {
    std::fs::read(path).map_err(|source| TlsError::Read {
        what,
        path: path.to_path_buf(),
        source,
    })
}

/// The learner's certificate chain and private key (PEM files).
#[derive(Clone, Debug)]
pub struct ServerTls {
    pub cert: PathBuf,
    pub key: PathBuf,
}

impl ServerTls {
    /// Both files, or neither (plaintext); one without the other is an error.
    pub fn from_flags(
        cert: Option<&Path>,
        key: Option<&Path>,
    ) -> Result<Option<Self>, &'static str> {
        match (cert, key) {
            (Some(c), Some(k)) => Ok(Some(Self {
                cert: c.to_path_buf(),
                key: k.to_path_buf(),
            })),
            (None, None) => Ok(None),
            _ => Err("--tls-cert and --tls-key go together"),
        }
    }

    pub fn config(&self) -> Result<ServerTlsConfig, TlsError> {
        let identity = Identity::from_pem(
            read("the TLS certificate", &self.cert)?,
            read("the TLS key", &self.key)?,
        );
        Ok(ServerTlsConfig::new().identity(identity))
    }
}

/// What a client trusts: the CA certificate (PEM) and, if the certificate names the learner
/// otherwise than the address does, the name to check.
#[derive(Clone, Debug)]
pub struct ClientTls {
    pub ca: PathBuf,
    pub domain: Option<String>,
}

impl ClientTls {
    pub fn config(&self) -> Result<ClientTlsConfig, TlsError> {
        let ca = Certificate::from_pem(read("the TLS CA certificate", &self.ca)?);
        let mut c = ClientTlsConfig::new().ca_certificate(ca);
        if let Some(d) = &self.domain {
            c = c.domain_name(d.clone());
        }
        Ok(c)
    }
}

/// The endpoint of a learner at `addr` (`host:port`, or a URL): `https://` with `tls`,
/// `http://` without.
pub fn endpoint(addr: &str, tls: Option<&ClientTls>) -> Result<Endpoint, TlsError> {
    let url = if addr.contains("://") {
        addr.to_string()
    } else if tls.is_some() {
        format!("https://{addr}")
    } else {
        format!("http://{addr}")
    };
    let mut e = Endpoint::from_shared(url)
        .map_err(|err| TlsError::Address(addr.to_string(), err))?
        .http2_keep_alive_interval(crate::KEEPALIVE_INTERVAL)
        .keep_alive_timeout(crate::KEEPALIVE_TIMEOUT)
        .keep_alive_while_idle(true);
    if let Some(t) = tls {
        e = e.tls_config(t.config()?).map_err(TlsError::Config)?;
    }
    Ok(e)
}

/// Connects to the learner at `addr`, over TLS when `tls` is given.
pub async fn connect(addr: &str, tls: Option<&ClientTls>) -> Result<Channel, ConnectError> {
    let e = endpoint(addr, tls)?;
    e.connect().await.map_err(|source| ConnectError::Connect {
        addr: addr.to_string(),
        source,
    })
}

/// Why a connection to the learner failed.
#[derive(Debug, thiserror::Error)]
pub enum ConnectError {
    #[error(transparent)]
    Tls(#[from] TlsError),
    #[error("connecting to the learner at {addr}: {source}")]
    Connect {
        addr: String,
        #[source]
        source: tonic::transport::Error,
    },
}
