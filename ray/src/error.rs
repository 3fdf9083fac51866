//! What can go wrong talking to a cluster.

/// A failed exchange with a Ray cluster. Texts that came from the cluster are quoted as one
/// escaped, shortened line.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RayError {
    /// The address cannot name a dashboard.
    #[error("Ray address `{address}`: {detail}")]
    BadAddress {
        /// The address as given (escaped).
        address: String,
        /// What is wrong with it.
        detail: String,
    },
    /// The token file cannot be used.
    #[error("Ray token file {file}: {detail}")]
    Token {
        /// The file.
        file: String,
        /// What is wrong with it.
        detail: String,
    },
    /// Nothing answers at the address, or the exchange broke off.
    #[error(
        "cannot reach the Ray cluster at {address}: {detail}; check that its head runs (`ray status` on it) and that \
         its dashboard listens at that address (`ray start --head --dashboard-host ...`; port 8265 by default)"
    )]
    Unreachable {
        /// The cluster.
        address: String,
        /// The transport's reason.
        detail: String,
    },
    /// The cluster wants a token, or another one.
    #[error(
        "the Ray cluster at {address} refused the request ({}); Ray 2.52+ clusters with token authentication need \
         the cluster's token in RAY_AUTH_TOKEN (or the file RAY_AUTH_TOKEN_PATH names, or ~/.ray/auth_token)",
        if *with_token { "the token sent was not accepted" } else { "no token was sent" }
    )]
    Unauthorized {
        /// The cluster.
        address: String,
        /// Whether a token was sent.
        with_token: bool,
    },
    /// The cluster answered with an error status.
    #[error("the Ray cluster at {address} refused {what} (HTTP {status}): {excerpt}")]
    Refused {
        /// The cluster.
        address: String,
        /// The request.
        what: String,
        /// The HTTP status.
        status: u16,
        /// The answer's last line, escaped and shortened.
        excerpt: String,
    },
    /// The cluster's answer is not what the Jobs API sends.
    #[error("the Ray cluster at {address} sent a malformed answer to {what}: {detail}")]
    Malformed {
        /// The cluster.
        address: String,
        /// The request.
        what: String,
        /// What is wrong with it.
        detail: String,
    },
    /// A job id that cannot be one of this client's.
    #[error("`{id}` is not a job id this client submits ([A-Za-z0-9_-], at most 128 characters)")]
    BadJobId {
        /// The id (escaped).
        id: String,
    },
}

impl RayError {
    /// Whether a later try may succeed without anyone changing anything: the cluster did not
    /// answer, or answered with a server error.
    pub fn is_transient(&self) -> bool {
        match self {
            RayError::Unreachable { .. } => true,
            RayError::Refused { status, .. } => *status >= 500,
            _ => false,
        }
    }
}

/// The last non-empty line of an answer (where a Python traceback names its exception), at
/// most 240 characters, control characters and bidirectional overrides escaped.
pub(crate) fn excerpt(body: &[u8]) -> String {
    let text = String::from_utf8_lossy(&body[..body.len().min(1 << 16)]);
    let line = text.lines().rev().map(str::trim).find(|l| !l.is_empty()).unwrap_or("(empty answer)");
    let mut short: String = line.chars().take(240).collect();
    if short.len() < line.len() {
        short.push('…');
    }
    dycot_interface::text::escape_controls(&short, false)
}

/// The innermost cause of a transport error (reqwest's outer messages say little).
pub(crate) fn root_cause(e: &(dyn std::error::Error + 'static)) -> String {
    let mut cur = e;
    while let Some(next) = cur.source() {
        cur = next;
    }
    cur.to_string()
}
