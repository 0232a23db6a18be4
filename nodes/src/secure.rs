//! Secure runs: the layout of a credentials folder (`auvnet keys init` writes it), the
//! access-control policy that says which node may publish which keys, and the Zenoh
//! configuration of a node started with `--secure DIR` (mutual TLS on every link, the
//! policy enforced by Zenoh itself on what each node receives).
//!
//! ```text
//! DIR/ca.pem                 the authority's certificate: every node's only root
//! DIR/ca-key.pem             the authority's key (0600); no node reads it
//! DIR/access.json5           the access-control policy (Zenoh's `access_control`)
//! DIR/nodes/<name>.pem       a node's certificate, subject CN = its node name
//! DIR/nodes/<name>-key.pem   its key (0600)
//! ```
//!
//! The policy mirrors [`crate::admission::rightful_sender`]: a certificate's common name is
//! its node name, and only that subject may put the keys the node is the rightful sender
//! of, or declare its liveliness token. Zenoh checks it on ingress, before a sample reaches
//! a subscriber, so a peer that holds a valid certificate but publishes under another
//! node's name is refused by every receiver that loaded the policy (in peer mode each node
//! enforces its own). The same holds for the queries of a rejoin: only AUV `i` may declare
//! the queryable of `auv/i/replica` and reply on it, only the world on `truth` and only the
//! source on `ping` ([`answers`]), so a member that answers in another's place is never
//! asked (its queryable's declaration is dropped) and its replies are dropped on arrival.
//! A peer without a certificate of the authority never completes the TLS handshake.

use std::path::{Path, PathBuf};

use auvnet_msgs::keys::ROOT;
use auvnet_msgs::NodeName;
use serde_json::{json, Value};

use crate::net::NodeError;

/// The authority's certificate, relative to the credentials folder.
pub const CA_CERT: &str = "ca.pem";
/// The authority's key.
pub const CA_KEY: &str = "ca-key.pem";
/// The access-control policy.
pub const POLICY: &str = "access.json5";
/// The folder of the nodes' certificates and keys.
pub const NODES: &str = "nodes";

/// A node's certificate in `dir`.
pub fn node_cert(dir: &Path, node: &str) -> PathBuf {
    dir.join(NODES).join(format!("{node}.pem"))
}

/// A node's key in `dir`.
pub fn node_key(dir: &Path, node: &str) -> PathBuf {
    dir.join(NODES).join(format!("{node}-key.pem"))
}

/// Every process of a fleet of `auvs` AUVs that joins the run over Zenoh: the source,
/// world, channel and recorder, the launcher and the modem emulator (they only watch),
/// each AUV and the modem bridge on its hull.
pub fn fleet_names(auvs: u32) -> Vec<String> {
    let mut names: Vec<String> = [
        NodeName::SOURCE,
        NodeName::WORLD,
        NodeName::CHANNEL,
        NodeName::RECORDER,
        NodeName::LAUNCHER,
        MODEM_SIM,
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    names.extend((0..auvs).map(|i| NodeName::auv(i).to_string()));
    names.extend((0..auvs).map(|i| NodeName::modem(i).to_string()));
    names
}

/// The name the modem emulator (`auvnet modem-sim --run`) joins a secure run under.
pub const MODEM_SIM: &str = "modem-sim";

/// The key expressions `node` may put, each with `*` for the run (the policy holds for
/// every run of the fleet), and those it may not even though the first ones include them.
/// The same partition as [`crate::admission::rightful_sender`] (a test checks it).
pub fn publishes(node: &str) -> (Vec<String>, Vec<String>) {
    let key = |rest: &str| format!("{ROOT}/*/{rest}");
    let mut deny = Vec::new();
    let mut allow = match node {
        NodeName::SOURCE => vec![key("ping"), key("end")],
        NodeName::WORLD => vec![key("truth"), key("auv/*/contacts")],
        NodeName::CHANNEL => vec![key("link/**")],
        NodeName::RECORDER => vec![key("written")],
        _ => match (node.strip_prefix("auv-"), node.strip_prefix("modem-")) {
            (Some(id), _) if id.parse::<u32>().is_ok() => {
                // Everything under its own name but the contacts the world draws for it.
                deny.push(key(&format!("auv/{id}/contacts")));
                vec![key(&format!("auv/{id}/**"))]
            }
            (_, Some(id)) if id.parse::<u32>().is_ok() => vec![key(&format!("modem/{id}/**"))],
            // The launcher and the emulator only listen.
            _ => return (Vec::new(), deny),
        },
    };
    // Every node that publishes sends its own log lines, on its own key alone.
    allow.push(key(&format!("log/{node}")));
    (allow, deny)
}

/// The keys `node` may serve a queryable on and reply on (each with `*` for the run): the
/// source its last ping, the world its truths, an AUV its own replica; nobody else any.
/// The rightful sender of each, as for a put (a test checks it).
pub fn answers(node: &str) -> Vec<String> {
    let key = |rest: &str| format!("{ROOT}/*/{rest}");
    match node {
        NodeName::SOURCE => vec![key("ping")],
        NodeName::WORLD => vec![key("truth")],
        _ => match node.strip_prefix("auv-") {
            Some(id) if id.parse::<u32>().is_ok() => vec![key(&format!("auv/{id}/replica"))],
            _ => Vec::new(),
        },
    }
}

/// The access-control policy of a fleet whose members are `names` (as Zenoh's
/// `access_control` section): by default everything is denied; every member may declare
/// subscribers and liveliness subscribers, ask queries and liveliness queries under
/// `auvnet/**`, and send anything under it; on ingress each member may put only the keys
/// [`publishes`] gives it, declare a queryable and reply only on the keys [`answers`] gives
/// it, and declare only its own liveliness token.
pub fn policy(names: &[String]) -> Value {
    let everything = format!("{ROOT}/**");
    let mut rules = vec![
        json!({
            "id": "members-listen",
            "messages": ["declare_subscriber", "declare_liveliness_subscriber",
                         "liveliness_query", "query"],
            "flows": ["ingress", "egress"],
            "permission": "allow",
            "key_exprs": [everything],
        }),
        json!({
            "id": "members-send",
            "messages": ["put", "delete", "liveliness_token", "declare_queryable", "reply"],
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": [everything],
        }),
    ];
    let mut subjects = vec![json!({ "id": "members", "cert_common_names": names })];
    let mut policies = vec![json!({
        "id": "members",
        "rules": ["members-listen", "members-send"],
        "subjects": ["members"],
    })];
    for name in names {
        let (allow, deny) = publishes(name);
        let mut own = vec![format!("{name}-alive")];
        rules.push(json!({
            "id": format!("{name}-alive"),
            "messages": ["liveliness_token"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": [format!("{ROOT}/*/alive/{name}")],
        }));
        if !allow.is_empty() {
            own.push(format!("{name}-puts"));
            rules.push(json!({
                "id": format!("{name}-puts"),
                "messages": ["put"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": allow,
            }));
        }
        let served = answers(name);
        if !served.is_empty() {
            own.push(format!("{name}-answers"));
            rules.push(json!({
                "id": format!("{name}-answers"),
                "messages": ["declare_queryable", "reply"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": served,
            }));
        }
        if !deny.is_empty() {
            own.push(format!("{name}-not"));
            rules.push(json!({
                "id": format!("{name}-not"),
                "messages": ["put"],
                "flows": ["ingress"],
                "permission": "deny",
                "key_exprs": deny,
            }));
        }
        subjects.push(json!({ "id": name, "cert_common_names": [name] }));
        policies.push(json!({ "id": name, "rules": own, "subjects": [name] }));
    }
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

/// One node's credentials in a folder, checked to be there.
#[derive(Debug, Clone)]
pub struct Credentials {
    pub ca: PathBuf,
    pub cert: PathBuf,
    pub key: PathBuf,
    pub policy: String,
}

impl Credentials {
    /// `node`'s credentials in `dir`; an error names the file that is missing.
    pub fn load(dir: &Path, node: &str) -> Result<Self, NodeError> {
        let need = |path: PathBuf| -> Result<PathBuf, NodeError> {
            if path.is_file() {
                Ok(path)
            } else {
                Err(NodeError::ZenohConfig {
                    key: "--secure".into(),
                    reason: format!(
                        "{} is missing (make the folder with `auvnet keys init`)",
                        path.display()
                    ),
                })
            }
        };
        let policy_path = need(dir.join(POLICY))?;
        let policy = std::fs::read_to_string(&policy_path).map_err(|e| NodeError::ZenohConfig {
            key: "--secure".into(),
            reason: format!("reading {}: {e}", policy_path.display()),
        })?;
        Ok(Self {
            ca: need(dir.join(CA_CERT))?,
            cert: need(node_cert(dir, node))?,
            key: need(node_key(dir, node))?,
            policy,
        })
    }

    /// Sets up `config` for mutual TLS with these credentials and the policy: TLS is the
    /// only link protocol, every endpoint in `endpoints` must be on `tls/`, and a node
    /// given none listens on `tls/[::]:0` (Zenoh's peer default is TCP).
    pub fn apply(&self, config: &mut zenoh::Config, listening: bool) -> Result<(), NodeError> {
        let mut set = |key: &str, value: String| {
            config
                .insert_json5(key, &value)
                .map_err(|e| NodeError::ZenohConfig {
                    key: key.to_owned(),
                    reason: e.to_string(),
                })
        };
        let path = |p: &Path| json!(p.display().to_string()).to_string();
        set("transport/link/protocols", r#"["tls"]"#.into())?;
        set("transport/link/tls/root_ca_certificate", path(&self.ca))?;
        set("transport/link/tls/listen_certificate", path(&self.cert))?;
        set("transport/link/tls/listen_private_key", path(&self.key))?;
        set("transport/link/tls/connect_certificate", path(&self.cert))?;
        set("transport/link/tls/connect_private_key", path(&self.key))?;
        set("transport/link/tls/enable_mtls", "true".into())?;
        set("transport/link/tls/verify_name_on_connect", "true".into())?;
        if !listening {
            set("listen/endpoints", r#"["tls/[::]:0"]"#.into())?;
        }
        set("access_control", self.policy.clone())
    }
}

/// Refuses an endpoint that is not TLS when a run is secure: it would be unauthenticated.
pub fn check_endpoint(flag: &str, endpoint: &str) -> Result<(), NodeError> {
    if endpoint.starts_with("tls/") {
        Ok(())
    } else {
        Err(NodeError::ZenohConfig {
            key: flag.to_owned(),
            reason: format!("{endpoint}: with --secure every endpoint must be tls/HOST:PORT"),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::admission::rightful_sender;
    use auvnet_msgs::{RunId, Topic};
    use zenoh::key_expr::KeyExpr;

    fn includes(pattern: &str, key: &str) -> bool {
        let pattern = KeyExpr::try_from(pattern).unwrap();
        pattern.includes(&KeyExpr::try_from(key).unwrap())
    }

    fn may_put(node: &str, key: &str) -> bool {
        let (allow, deny) = publishes(node);
        allow.iter().any(|p| includes(p, key)) && !deny.iter().any(|p| includes(p, key))
    }

    /// Every key of a run may be put by its rightful sender and by no other member: the
    /// policy and the admission checks say the same.
    #[test]
    fn each_key_is_put_by_its_rightful_sender_alone() {
        let run = RunId::new("r1").unwrap();
        let names = fleet_names(3);
        let mut topics = vec![
            Topic::Ping,
            Topic::End,
            Topic::Written,
            Topic::Truth,
            Topic::LinkStats,
        ];
        for node in ["source", "world", "channel", "recorder"] {
            topics.push(Topic::Log {
                node: auvnet_msgs::NodeName::new(node).unwrap(),
            });
        }
        for a in 0..3 {
            topics.extend([
                Topic::Nav { auv: a },
                Topic::Contacts { auv: a },
                Topic::Report { auv: a },
                Topic::Summary { auv: a },
                Topic::Plan { auv: a },
                Topic::Snapshot { auv: a },
                Topic::Particles { auv: a },
                Topic::LinkClosed { to: a },
                Topic::ModemStats { auv: a },
                Topic::Log {
                    node: auvnet_msgs::NodeName::auv(a),
                },
                Topic::Log {
                    node: auvnet_msgs::NodeName::modem(a),
                },
            ]);
            for b in 0..3 {
                topics.push(Topic::LinkReport { from: a, to: b });
                topics.push(Topic::ModemReport { to: a, from: b });
            }
        }
        for topic in &topics {
            let key = topic.key(&run);
            let rightful = rightful_sender(topic).unwrap().to_string();
            let putters: Vec<&String> = names.iter().filter(|n| may_put(n, &key)).collect();
            assert_eq!(putters, vec![&rightful], "{key}");
        }
    }

    /// Every queryable key of a run (the last ping, the truths, each AUV's replica) may be
    /// served and answered on by its rightful sender and by no other member.
    #[test]
    fn each_query_is_answered_by_its_rightful_sender_alone() {
        let run = RunId::new("r1").unwrap();
        let names = fleet_names(3);
        let mut topics = vec![Topic::Ping, Topic::Truth];
        topics.extend((0..3).map(|auv| Topic::Replica { auv }));
        for topic in &topics {
            let key = topic.key(&run);
            let rightful = rightful_sender(topic).unwrap().to_string();
            let answerers: Vec<&String> = names
                .iter()
                .filter(|n| answers(n).iter().any(|p| includes(p, &key)))
                .collect();
            assert_eq!(answerers, vec![&rightful], "{key}");
        }
        // Nothing else: a wildcard queryable is nobody's.
        for name in &names {
            for pattern in answers(name) {
                assert!(
                    !includes(&pattern, &format!("{ROOT}/r1/**")),
                    "{name}: {pattern}"
                );
                assert!(
                    !includes(&pattern, &format!("{ROOT}/r1/auv/*/replica")),
                    "{name}"
                );
            }
        }
    }

    #[test]
    fn the_policy_is_one_zenoh_takes() {
        let mut config = zenoh::Config::default();
        let text = policy(&fleet_names(2)).to_string();
        config.insert_json5("access_control", &text).unwrap();
        assert_eq!(
            config.get_json("access_control/enabled").unwrap(),
            "true",
            "{text}"
        );
    }

    #[test]
    fn plain_endpoints_are_refused() {
        assert!(check_endpoint("-e", "tls/127.0.0.1:7447").is_ok());
        let err = check_endpoint("-l", "tcp/127.0.0.1:0").unwrap_err();
        assert!(err.to_string().contains("tcp/127.0.0.1:0"), "{err}");
    }
}
