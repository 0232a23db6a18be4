//! `auvnet keys init DIR --auvs N`: the credentials of a secure fleet, in pure Rust
//! (rcgen): a certificate authority, one certificate and key per node that joins a run
//! over Zenoh (subject CN = its node name, valid as both TLS server and client, since a
//! peer both listens and connects), and the access-control policy of
//! `auvnet_nodes::secure`. The layout is that module's. Keys are written 0600 and never
//! over an existing folder's unless `--force`.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use auvnet_nodes::secure;
use clap::{Args, Subcommand};
use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};

#[derive(Debug, Subcommand)]
pub enum KeysCommand {
    /// A certificate authority, one certificate per node and the access-control policy.
    Init(InitArgs),
}

#[derive(Debug, Args)]
pub struct InitArgs {
    /// The folder to write (created if missing).
    pub dir: PathBuf,
    /// The fleet's size: certificates for auv-0..auv-{N-1} and their modem bridges.
    #[arg(long)]
    pub auvs: u32,
    /// Names (DNS) or IP addresses the nodes are reached at, in every node's certificate
    /// (checked by the connecting side). Repeatable; default localhost and 127.0.0.1.
    #[arg(long = "san", value_name = "NAME_OR_IP")]
    pub sans: Vec<String>,
    /// How many days the certificates are valid.
    #[arg(long, default_value_t = 365)]
    pub days: u32,
    /// Overwrite the credentials already in DIR.
    #[arg(long)]
    pub force: bool,
}

pub fn keys(command: &KeysCommand) -> Result<()> {
    match command {
        KeysCommand::Init(args) => {
            let names = init(args)?;
            eprintln!(
                "{} certificates and the access policy in {}",
                names.len(),
                args.dir.display()
            );
            Ok(())
        }
    }
}

/// Writes the credentials; returns the node names certified.
pub fn init(args: &InitArgs) -> Result<Vec<String>> {
    ensure!(
        args.auvs > 0,
        "--auvs {}: a fleet has at least one AUV",
        args.auvs
    );
    ensure!(
        args.days > 0,
        "--days 0: the certificates would never be valid"
    );
    let dir = &args.dir;
    let ours = [
        dir.join(secure::CA_CERT),
        dir.join(secure::CA_KEY),
        dir.join(secure::POLICY),
        dir.join(secure::NODES),
    ];
    if let Some(existing) = ours.iter().find(|p| p.exists()) {
        if !args.force {
            bail!(
                "{} exists: {} already holds credentials (--force to replace them)",
                existing.display(),
                dir.display()
            );
        }
        for path in &ours {
            let removed = if path.is_dir() {
                std::fs::remove_dir_all(path)
            } else {
                std::fs::remove_file(path)
            };
            match removed {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                    return Err(e).with_context(|| format!("removing {}", path.display()));
                }
                _ => {}
            }
        }
    }
    let nodes = dir.join(secure::NODES);
    std::fs::create_dir_all(&nodes).with_context(|| format!("creating {}", nodes.display()))?;

    let now = time::OffsetDateTime::now_utc();
    // An hour back, for clocks a little behind this one's.
    let not_before = now - time::Duration::hours(1);
    let not_after = now + time::Duration::days(i64::from(args.days));

    let mut ca = CertificateParams::new(Vec::new())?;
    ca.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    ca.distinguished_name
        .push(DnType::CommonName, "auvnet fleet authority");
    ca.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    ca.not_before = not_before;
    ca.not_after = not_after;
    let ca_key = KeyPair::generate()?;
    let ca_cert = ca.self_signed(&ca_key)?;
    write_file(&dir.join(secure::CA_KEY), &ca_key.serialize_pem(), true)?;
    write_file(&dir.join(secure::CA_CERT), &ca_cert.pem(), false)?;
    let issuer = Issuer::new(ca, ca_key);

    let sans = if args.sans.is_empty() {
        vec!["localhost".to_owned(), "127.0.0.1".to_owned()]
    } else {
        args.sans.clone()
    };
    let names = secure::fleet_names(args.auvs);
    for name in &names {
        let mut leaf = CertificateParams::new(sans.clone())
            .with_context(|| format!("--san {}", sans.join(",")))?;
        leaf.distinguished_name
            .push(DnType::CommonName, name.as_str());
        leaf.use_authority_key_identifier_extension = true;
        leaf.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        leaf.extended_key_usages = vec![
            ExtendedKeyUsagePurpose::ServerAuth,
            ExtendedKeyUsagePurpose::ClientAuth,
        ];
        leaf.not_before = not_before;
        leaf.not_after = not_after;
        let key = KeyPair::generate()?;
        let cert = leaf.signed_by(&key, &issuer)?;
        write_file(&secure::node_key(dir, name), &key.serialize_pem(), true)?;
        write_file(&secure::node_cert(dir, name), &cert.pem(), false)?;
    }
    let policy = format!(
        "// auvnet's access-control policy for a fleet of {} AUVs (Zenoh `access_control`),\n\
         // written by `auvnet keys init`: each node may put only its own keys, and serve\n\
         // and answer only its own queries (an AUV its replica, the world the truths, the\n\
         // source the last ping).\n{}\n",
        args.auvs,
        serde_json::to_string_pretty(&secure::policy(&names))?
    );
    write_file(&dir.join(secure::POLICY), &policy, false)?;
    Ok(names)
}

/// Writes a new file; a key is created 0600 (never readable by others, not even briefly).
fn write_file(path: &Path, text: &str, secret: bool) -> Result<()> {
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create_new(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        options.mode(if secret { 0o600 } else { 0o644 });
    }
    let mut file = options
        .open(path)
        .with_context(|| format!("creating {}", path.display()))?;
    file.write_all(text.as_bytes())
        .and_then(|()| file.sync_all())
        .with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(dir: &Path, force: bool) -> InitArgs {
        InitArgs {
            dir: dir.to_path_buf(),
            auvs: 2,
            sans: Vec::new(),
            days: 2,
            force,
        }
    }

    #[test]
    fn writes_every_node_and_refuses_to_overwrite() {
        let dir = std::env::temp_dir().join(format!("auvnet-keys-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let names = init(&args(&dir, false)).unwrap();
        for name in ["source", "world", "channel", "recorder", "auv-1", "modem-1"] {
            assert!(names.iter().any(|n| n == name), "{name}");
            auvnet_nodes::secure::Credentials::load(&dir, name).unwrap();
        }
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = |p: PathBuf| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode(dir.join(secure::CA_KEY)), 0o600);
            assert_eq!(mode(secure::node_key(&dir, "auv-0")), 0o600);
        }
        let before = std::fs::read(secure::node_key(&dir, "auv-0")).unwrap();
        let err = init(&args(&dir, false)).unwrap_err();
        assert!(format!("{err:#}").contains("--force"), "{err:#}");
        assert_eq!(
            before,
            std::fs::read(secure::node_key(&dir, "auv-0")).unwrap()
        );
        init(&args(&dir, true)).unwrap();
        assert_ne!(
            before,
            std::fs::read(secure::node_key(&dir, "auv-0")).unwrap()
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
