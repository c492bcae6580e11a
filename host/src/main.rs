//! The `handcount` command line: a thin shell over the library.

mod cli;

use clap::Parser;

fn main() -> std::process::ExitCode {
    // Die quietly of SIGPIPE when the reader goes away (`handcount count ... |
    // head -1`), as Unix tools do, instead of panicking in `println!`.
    #[cfg(unix)]
    // SAFETY: restoring a signal's default disposition before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    let args = cli::Cli::parse();
    match cli::run(args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", cli::error_text(&e));
            std::process::ExitCode::FAILURE
        }
    }
}
