//! Hints in the command line's words: the library's errors name settings and paths, and each
//! verb adds, after the message, a `hint:` with its own flags (`hbl record` suggests
//! `--append` for a dataset that exists, `hbl store merge` suggests nothing).

/// `error` as an `anyhow::Error` whose message is the error's, then `; hint: HINT` when there
/// is one. The error stays in the chain (so it can still be downcast), where the printer skips
/// its message, already said.
pub(crate) fn with_hint<E>(error: E, hint: Option<&str>) -> anyhow::Error
where
    E: std::error::Error + Send + Sync + 'static,
{
    match hint {
        Some(hint) => {
            let message = format!("{error}; hint: {hint}");
            anyhow::Error::new(error).context(message)
        }
        None => anyhow::Error::new(error),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_hint_follows_the_message_once() {
        let e = with_hint(
            std::io::Error::other("a dataset already exists at /d"),
            Some("pass --append to add to it"),
        );
        assert_eq!(
            super::super::format_chain(&e),
            "a dataset already exists at /d; hint: pass --append to add to it"
        );
        assert!(e.downcast_ref::<std::io::Error>().is_some());
        let plain = with_hint(std::io::Error::other("x"), None);
        assert_eq!(super::super::format_chain(&plain), "x");
    }
}
