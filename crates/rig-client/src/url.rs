//! Where a rig agent finds its actuator: a device URL.
//!
//! - `tcp://HOST:PORT`: a device (or `twintune rig-sim`) speaking the line protocol over TCP.
//! - `serial:PATH[?baud=N]`: the same protocol on a serial line (default 115200 baud).
//! - `sim:CRYSTAL.toml`: no wire at all, the simulated crystal in process.

use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;

/// Baud rate of a serial device URL without `?baud=`.
pub const DEFAULT_BAUD: u32 = 115_200;

#[derive(Clone, Debug, PartialEq, Eq)]
pub enum DeviceUrl {
    Tcp { host: String, port: u16 },
    Serial { path: PathBuf, baud: u32 },
    Sim { crystal: PathBuf },
}

#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum DeviceUrlError {
    #[error(
        "device url {url:?}: unknown scheme, expected tcp://HOST:PORT, serial:PATH[?baud=N] or sim:CRYSTAL.toml"
    )]
    UnknownScheme { url: String },
    #[error("device url {url:?}: missing host, expected tcp://HOST:PORT")]
    MissingHost { url: String },
    #[error("device url {url:?}: missing port, expected tcp://HOST:PORT")]
    MissingPort { url: String },
    #[error("device url {url:?}: port {port:?} is not a number in 1..=65535")]
    BadPort { url: String, port: String },
    #[error("device url {url:?}: tcp address takes no path or query, got {rest:?}")]
    TcpTrailing { url: String, rest: String },
    #[error("device url {url:?}: missing path")]
    MissingPath { url: String },
    #[error("device url {url:?}: unknown serial option {option:?}, only baud=N is known")]
    UnknownOption { url: String, option: String },
    #[error("device url {url:?}: baud {baud:?} is not a positive number")]
    BadBaud { url: String, baud: String },
}

impl FromStr for DeviceUrl {
    type Err = DeviceUrlError;

    fn from_str(url: &str) -> Result<DeviceUrl, DeviceUrlError> {
        let owned = || url.to_string();
        if let Some(addr) = url.strip_prefix("tcp://") {
            if let Some(i) = addr.find(['/', '?']) {
                return Err(DeviceUrlError::TcpTrailing {
                    url: owned(),
                    rest: addr[i..].to_string(),
                });
            }
            // `[::1]:7000` for IPv6, `host:7000` otherwise.
            let (host, port) = if let Some(v6) = addr.strip_prefix('[') {
                let (host, after) = v6
                    .split_once(']')
                    .ok_or(DeviceUrlError::MissingPort { url: owned() })?;
                let port = after
                    .strip_prefix(':')
                    .ok_or(DeviceUrlError::MissingPort { url: owned() })?;
                (host, port)
            } else {
                addr.rsplit_once(':')
                    .ok_or(DeviceUrlError::MissingPort { url: owned() })?
            };
            if host.is_empty() {
                return Err(DeviceUrlError::MissingHost { url: owned() });
            }
            if port.is_empty() {
                return Err(DeviceUrlError::MissingPort { url: owned() });
            }
            let port = port
                .parse::<u16>()
                .ok()
                .filter(|&p| p != 0)
                .ok_or_else(|| DeviceUrlError::BadPort {
                    url: owned(),
                    port: port.to_string(),
                })?;
            return Ok(DeviceUrl::Tcp {
                host: host.to_string(),
                port,
            });
        }
        if let Some(rest) = url.strip_prefix("serial:") {
            let (path, query) = match rest.split_once('?') {
                Some((p, q)) => (p, Some(q)),
                None => (rest, None),
            };
            if path.is_empty() {
                return Err(DeviceUrlError::MissingPath { url: owned() });
            }
            let mut baud = DEFAULT_BAUD;
            for option in query.into_iter().flat_map(|q| q.split('&')) {
                let value =
                    option
                        .strip_prefix("baud=")
                        .ok_or_else(|| DeviceUrlError::UnknownOption {
                            url: owned(),
                            option: option.to_string(),
                        })?;
                baud = value
                    .parse::<u32>()
                    .ok()
                    .filter(|&b| b > 0)
                    .ok_or_else(|| DeviceUrlError::BadBaud {
                        url: owned(),
                        baud: value.to_string(),
                    })?;
            }
            return Ok(DeviceUrl::Serial {
                path: PathBuf::from(path),
                baud,
            });
        }
        if let Some(path) = url.strip_prefix("sim:") {
            if path.is_empty() {
                return Err(DeviceUrlError::MissingPath { url: owned() });
            }
            return Ok(DeviceUrl::Sim {
                crystal: PathBuf::from(path),
            });
        }
        Err(DeviceUrlError::UnknownScheme { url: owned() })
    }
}

impl fmt::Display for DeviceUrl {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DeviceUrl::Tcp { host, port } if host.contains(':') => {
                write!(f, "tcp://[{host}]:{port}")
            }
            DeviceUrl::Tcp { host, port } => write!(f, "tcp://{host}:{port}"),
            DeviceUrl::Serial { path, baud } => write!(f, "serial:{}?baud={baud}", path.display()),
            DeviceUrl::Sim { crystal } => write!(f, "sim:{}", crystal.display()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(url: &str) -> Result<DeviceUrl, DeviceUrlError> {
        url.parse()
    }

    #[test]
    fn tcp_urls_parse_host_and_port() {
        assert_eq!(
            parse("tcp://127.0.0.1:7000"),
            Ok(DeviceUrl::Tcp {
                host: "127.0.0.1".into(),
                port: 7000
            })
        );
        assert_eq!(
            parse("tcp://rig-3.lab:1"),
            Ok(DeviceUrl::Tcp {
                host: "rig-3.lab".into(),
                port: 1
            })
        );
        assert_eq!(
            parse("tcp://[::1]:7000"),
            Ok(DeviceUrl::Tcp {
                host: "::1".into(),
                port: 7000
            })
        );
    }

    #[test]
    fn serial_urls_default_the_baud() {
        assert_eq!(
            parse("serial:/dev/ttyUSB0"),
            Ok(DeviceUrl::Serial {
                path: "/dev/ttyUSB0".into(),
                baud: DEFAULT_BAUD
            })
        );
        assert_eq!(
            parse("serial:/dev/ttyACM1?baud=9600"),
            Ok(DeviceUrl::Serial {
                path: "/dev/ttyACM1".into(),
                baud: 9600
            })
        );
    }

    #[test]
    fn sim_urls_name_a_crystal_file() {
        assert_eq!(
            parse("sim:crystals/a.toml"),
            Ok(DeviceUrl::Sim {
                crystal: "crystals/a.toml".into()
            })
        );
    }

    #[test]
    fn display_parses_back_to_the_same_url() {
        for url in [
            "tcp://h:5",
            "tcp://[::1]:7000",
            "serial:/dev/ttyS0?baud=57600",
            "sim:x.toml",
        ] {
            let parsed = parse(url).unwrap();
            assert_eq!(parsed.to_string(), url);
            assert_eq!(parse(&parsed.to_string()).unwrap(), parsed);
        }
    }

    #[test]
    fn malformed_urls_get_specific_errors() {
        let u = |s: &str| s.to_string();
        assert_eq!(
            parse("http://x:1"),
            Err(DeviceUrlError::UnknownScheme {
                url: u("http://x:1")
            })
        );
        assert_eq!(
            parse("tcp://host"),
            Err(DeviceUrlError::MissingPort {
                url: u("tcp://host")
            })
        );
        assert_eq!(
            parse("tcp://host:"),
            Err(DeviceUrlError::MissingPort {
                url: u("tcp://host:")
            })
        );
        assert_eq!(
            parse("tcp://:80"),
            Err(DeviceUrlError::MissingHost {
                url: u("tcp://:80")
            })
        );
        assert!(
            matches!(parse("tcp://h:0"), Err(DeviceUrlError::BadPort { port, .. }) if port == "0")
        );
        assert!(matches!(
            parse("tcp://h:70000"),
            Err(DeviceUrlError::BadPort { .. })
        ));
        assert!(
            matches!(parse("tcp://h:80/x"), Err(DeviceUrlError::TcpTrailing { rest, .. }) if rest == "/x")
        );
        assert!(matches!(
            parse("serial:"),
            Err(DeviceUrlError::MissingPath { .. })
        ));
        assert!(matches!(
            parse("serial:/dev/x?baud=fast"),
            Err(DeviceUrlError::BadBaud { .. })
        ));
        assert!(matches!(
            parse("serial:/dev/x?baud=0"),
            Err(DeviceUrlError::BadBaud { .. })
        ));
        assert!(
            matches!(parse("serial:/dev/x?parity=odd"), Err(DeviceUrlError::UnknownOption { option, .. }) if option == "parity=odd")
        );
        assert!(matches!(
            parse("sim:"),
            Err(DeviceUrlError::MissingPath { .. })
        ));
    }

    #[test]
    fn error_messages_name_the_url() {
        let e = parse("tcp://h:x").unwrap_err().to_string();
        assert_eq!(
            e,
            "device url \"tcp://h:x\": port \"x\" is not a number in 1..=65535"
        );
    }
}
