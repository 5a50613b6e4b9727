//! `dynamite credentials`: a run's certificate authority and a certificate for every role, for
//! a secure bus across machines (`dynamite up` makes its own on loopback).

use std::path::PathBuf;

use bus::secure::{Credentials, Role};

/// Arguments of `dynamite credentials`.
#[derive(Debug, clap::Args)]
pub struct CredentialsArgs {
    /// Directory to write `ca.pem` and `<role>.pem` / `<role>.key` into.
    #[arg(long)]
    out: PathBuf,
    /// A name or address clients reach the router by (repeatable; `localhost`, `127.0.0.1` and
    /// `::1` are always included).
    #[arg(long)]
    host: Vec<String>,
}

/// Writes the credentials and says which file goes where.
pub fn run(args: &CredentialsArgs) -> anyhow::Result<()> {
    let c = Credentials::generate(&args.out, &args.host)?;
    println!("credentials in {}", c.dir().display());
    for role in Role::ALL {
        println!(
            "  {:<9} {} {}",
            role.name(),
            c.cert(role).display(),
            c.key(role).display()
        );
    }
    println!(
        "copy the directory to every machine of the run, keep it private, and start each service with --secure {}",
        c.dir().display()
    );
    Ok(())
}
