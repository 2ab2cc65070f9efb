//! One value parser for every boolean flag that an environment variable can set.
//!
//! clap's default for a `bool` flag accepts only `true` and `false` from the environment, so
//! `PANOLOC_READ_ONLY=1` was an error. [`parse`] accepts what shells and container files write:
//! `1`/`0`, `true`/`false`, `yes`/`no`, `on`/`off` (any case, surrounding spaces ignored), and an
//! empty value as false (set but blank, as `VAR=` leaves it). Anything else is an error that lists
//! them, so a typo never silently flips a switch. On the command line the flag stays a plain flag
//! (`--read-only`, no value).
//!
//! Use it as `#[arg(long, env = "PANOLOC_X", value_parser = env_bool::parse)]` on a `bool` field.

/// Parses a boolean flag's value (see the module docs).
pub fn parse(value: &str) -> Result<bool, String> {
    match value.trim().to_ascii_lowercase().as_str() {
        "1" | "true" | "yes" | "on" => Ok(true),
        "0" | "false" | "no" | "off" | "" => Ok(false),
        // clap's error names the flag and quotes the value.
        _ => Err("expected one of 1/0, true/false, yes/no, on/off (any case)".to_string()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_the_usual_spellings_in_any_case() {
        for v in ["1", "true", "TRUE", "Yes", "on", " 1 "] {
            assert_eq!(parse(v), Ok(true), "{v:?}");
        }
        for v in ["0", "false", "False", "NO", "off", ""] {
            assert_eq!(parse(v), Ok(false), "{v:?}");
        }
        for v in ["2", "ture", "enabled"] {
            assert!(parse(v).unwrap_err().contains("1/0, true/false, yes/no"), "{v:?}");
        }
    }
}
