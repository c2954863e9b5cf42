//! A scene name a client sent, as it may be echoed back (errors, logs, gRPC
//! trailers): the client's string is neither trusted in length nor in content.

/// The longest name echoed whole; scene names of the repository are file stems and
/// metadata values far below it.
pub const ECHOED_NAME_CHARS: usize = 64;

/// `name` with control characters escaped (a newline cannot start a forged log line)
/// and cut to [`ECHOED_NAME_CHARS`] characters, marked with `…` when it was cut.
pub fn echoed(name: &str) -> String {
    let mut shown: String = name.chars().take(ECHOED_NAME_CHARS).flat_map(char::escape_debug).collect();
    if name.chars().nth(ECHOED_NAME_CHARS).is_some() {
        shown.push('…');
    }
    shown
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn short_names_are_echoed_as_sent() {
        assert_eq!(echoed("lobby"), "lobby");
        assert_eq!(echoed(&"a".repeat(ECHOED_NAME_CHARS)), "a".repeat(ECHOED_NAME_CHARS));
    }

    #[test]
    fn long_names_are_cut_and_marked() {
        let shown = echoed(&"é".repeat(100_000));
        assert_eq!(shown, format!("{}…", "é".repeat(ECHOED_NAME_CHARS)));
    }

    #[test]
    fn control_characters_are_escaped() {
        assert_eq!(echoed("a\nb\u{1b}[31m"), "a\\nb\\u{1b}[31m");
    }
}
