//! `recoater`: the daemon and its command line (see [`recoater::cli`]).

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = recoater::cli::Cli::parse();
    recoater::cli::init_logging(cli.log_json);
    recoater::cli::run(cli)
}
