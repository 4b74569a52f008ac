//! Exit codes: 0 success, 1 failure, 2 usage or input error (clap uses 2 for
//! usage errors itself; bad files and values are marked with [`InputError`]).
//! A command reports an error only by returning it: [`report_and_exit`] is
//! the one place that prints it and picks the code.

use std::fmt;

/// Marks an error as the user's input being wrong (exit code 2).
#[derive(Debug)]
pub struct InputError(pub anyhow::Error);

impl fmt::Display for InputError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:#}", self.0)
    }
}

impl std::error::Error for InputError {}

pub trait InputContext<T> {
    /// Wraps the error as an input error with `what` (naming the file or flag).
    fn input(self, what: impl fmt::Display) -> anyhow::Result<T>;
}

impl<T, E: Into<anyhow::Error>> InputContext<T> for Result<T, E> {
    fn input(self, what: impl fmt::Display) -> anyhow::Result<T> {
        self.map_err(|e| anyhow::Error::new(InputError(e.into().context(what.to_string()))))
    }
}

pub fn input_error(message: impl fmt::Display) -> anyhow::Error {
    anyhow::Error::new(InputError(anyhow::anyhow!("{message}")))
}

pub fn report_and_exit(result: anyhow::Result<i32>) -> ! {
    match result {
        Ok(code) => std::process::exit(code),
        Err(err) => {
            let code = if err.chain().any(|c| c.is::<InputError>()) {
                2
            } else {
                1
            };
            eprintln!("error: {err:#}");
            std::process::exit(code)
        }
    }
}
