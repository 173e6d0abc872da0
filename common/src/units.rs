//! Byte sizes: the one parser and formatter of the workspace, used by job
//! TOML (`cache_per_worker = "64MB"`) and by every command-line flag that
//! takes a size (`paravol render --memory 64MB`).
//!
//! Accepted: a non-negative number (integer, or decimal like `1.5`), an
//! optional space, and an optional unit, case-insensitive: `B`, `K`/`KB`/
//! `KiB`, `M`/`MB`/`MiB`, `G`/`GB`/`GiB`, `T`/`TB`/`TiB`.
//!
//! Invariants:
//! - every unit is a power of 1024: `KB` means the same as `KiB` (1024
//!   bytes), as `paravol render --memory` always read it; there are no
//!   powers of 1000 here, so a size never means two things;
//! - a fractional size is rounded down to whole bytes, exactly (integer
//!   arithmetic, no floating point);
//! - [`ByteSize::parse`] never panics; its error names the text and the
//!   problem;
//! - the TOML form ([`ByteSize`]'s `Serialize`) parses back to the same
//!   number of bytes.

use std::fmt;

use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// A byte count, written as an integer or a string with a unit (`"256MiB"`,
/// `"1 GB"`, `"4096"`); every unit is a power of 1024.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct ByteSize(pub u64);

/// The binary units, largest first, in their canonical spelling.
const UNITS: [(&str, u64); 4] = [
    ("TiB", 1 << 40),
    ("GiB", 1 << 30),
    ("MiB", 1 << 20),
    ("KiB", 1 << 10),
];

/// What a usage error says.
const USAGE: &str = "write a size like 4096, \"64MB\" or \"1.5 GiB\" (units B, KB/KiB, MB/MiB, GB/GiB, TB/TiB, all powers of 1024)";

impl ByteSize {
    /// Parses `"<number>[ ]<unit>"` (see the module doc).
    pub fn parse(text: &str) -> Result<ByteSize, String> {
        let trimmed = text.trim();
        let end = trimmed
            .find(|c: char| !(c.is_ascii_digit() || c == '.'))
            .unwrap_or(trimmed.len());
        let (number, unit) = trimmed.split_at(end);
        let unit = unit.trim_start();
        let (whole, fraction) = number.split_once('.').unwrap_or((number, ""));
        if whole.is_empty()
            || fraction.contains('.')
            || (number.contains('.') && fraction.is_empty())
        {
            return Err(format!("\"{text}\" is not a byte size: {USAGE}"));
        }
        let scale = unit_scale(unit)
            .ok_or_else(|| format!("\"{text}\": unknown unit \"{unit}\" ({USAGE})"))?;
        let too_large = || format!("\"{text}\" is too large a byte size");
        let whole: u64 = whole.parse().map_err(|_| too_large())?;
        let mut bytes = whole.checked_mul(scale).ok_or_else(too_large)?;
        if !fraction.is_empty() {
            // Exact: fraction digits × scale / 10^digits, rounded down.
            // At most 18 digits count, so 10^digits fits in u64 and the
            // product in u128.
            let digits = &fraction[..fraction.len().min(18)];
            let numerator: u128 = digits.parse().map_err(|_| too_large())?;
            let denominator = 10u128.pow(digits.len() as u32);
            let part = numerator * u128::from(scale) / denominator;
            let part = u64::try_from(part).map_err(|_| too_large())?;
            bytes = bytes.checked_add(part).ok_or_else(too_large)?;
        }
        Ok(ByteSize(bytes))
    }

    /// The compact form: `"256MiB"` when a unit divides it, else the bare
    /// number.
    pub fn compact(self) -> String {
        match UNITS
            .iter()
            .find(|(_, s)| self.0 != 0 && self.0.is_multiple_of(*s))
        {
            Some((name, s)) => format!("{}{name}", self.0 / s),
            None => self.0.to_string(),
        }
    }
}

/// The scale of a unit, case-insensitive; `None` for an unknown one.
fn unit_scale(unit: &str) -> Option<u64> {
    Some(match unit.to_ascii_lowercase().as_str() {
        "" | "b" => 1,
        "k" | "kb" | "kib" => 1 << 10,
        "m" | "mb" | "mib" => 1 << 20,
        "g" | "gb" | "gib" => 1 << 30,
        "t" | "tb" | "tib" => 1 << 40,
        _ => return None,
    })
}

impl std::str::FromStr for ByteSize {
    type Err = String;

    fn from_str(text: &str) -> Result<ByteSize, String> {
        ByteSize::parse(text)
    }
}

impl fmt::Display for ByteSize {
    /// Human form: `256 MiB`, `31.5 KiB`, `100 B`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match UNITS.iter().find(|(_, s)| self.0 >= *s) {
            Some((name, s)) if self.0.is_multiple_of(*s) => write!(f, "{} {name}", self.0 / s),
            Some((name, s)) => write!(f, "{:.1} {name}", self.0 as f64 / *s as f64),
            None => write!(f, "{} B", self.0),
        }
    }
}

impl Serialize for ByteSize {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(&self.compact())
    }
}

impl<'de> Deserialize<'de> for ByteSize {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<ByteSize, D::Error> {
        struct Visitor;
        impl serde::de::Visitor<'_> for Visitor {
            type Value = ByteSize;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("bytes as an integer or a string like \"256MiB\"")
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<ByteSize, E> {
                u64::try_from(v)
                    .map(ByteSize)
                    .map_err(|_| E::custom(format!("{v} bytes is negative")))
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<ByteSize, E> {
                Ok(ByteSize(v))
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<ByteSize, E> {
                ByteSize::parse(v).map_err(E::custom)
            }
        }
        deserializer.deserialize_any(Visitor)
    }
}

#[cfg(test)]
mod tests {
    use expect_test::{Expect, expect};

    use super::*;

    fn check(text: &str, expect: Expect) {
        let outcome = match ByteSize::parse(text) {
            Ok(b) => format!("{} bytes = {b} = {}", b.0, b.compact()),
            Err(e) => e,
        };
        expect.assert_eq(&outcome);
    }

    #[test]
    fn both_spellings_mean_powers_of_1024() {
        check("4096", expect!["4096 bytes = 4 KiB = 4KiB"]);
        check("7B", expect!["7 bytes = 7 B = 7"]);
        check("1KiB", expect!["1024 bytes = 1 KiB = 1KiB"]);
        check("1KB", expect!["1024 bytes = 1 KiB = 1KiB"]);
        check("1k", expect!["1024 bytes = 1 KiB = 1KiB"]);
        check("64MB", expect!["67108864 bytes = 64 MiB = 64MiB"]);
        check(" 3 MiB ", expect!["3145728 bytes = 3 MiB = 3MiB"]);
        check("2G", expect!["2147483648 bytes = 2 GiB = 2GiB"]);
        check("2 gb", expect!["2147483648 bytes = 2 GiB = 2GiB"]);
        check("1TiB", expect!["1099511627776 bytes = 1 TiB = 1TiB"]);
        check("1TB", expect!["1099511627776 bytes = 1 TiB = 1TiB"]);
        check("1.5GiB", expect!["1610612736 bytes = 1.5 GiB = 1536MiB"]);
        check("0.5 KB", expect!["512 bytes = 512 B = 512"]);
        check("0", expect!["0 bytes = 0 B = 0"]);
    }

    #[test]
    fn bad_input_names_the_problem() {
        check(
            "",
            expect![[
                r#""" is not a byte size: write a size like 4096, "64MB" or "1.5 GiB" (units B, KB/KiB, MB/MiB, GB/GiB, TB/TiB, all powers of 1024)"#
            ]],
        );
        check(
            "MiB",
            expect![[
                r#""MiB" is not a byte size: write a size like 4096, "64MB" or "1.5 GiB" (units B, KB/KiB, MB/MiB, GB/GiB, TB/TiB, all powers of 1024)"#
            ]],
        );
        check(
            "12 parsecs",
            expect![[
                r#""12 parsecs": unknown unit "parsecs" (write a size like 4096, "64MB" or "1.5 GiB" (units B, KB/KiB, MB/MiB, GB/GiB, TB/TiB, all powers of 1024))"#
            ]],
        );
        check(
            "-5M",
            expect![[
                r#""-5M" is not a byte size: write a size like 4096, "64MB" or "1.5 GiB" (units B, KB/KiB, MB/MiB, GB/GiB, TB/TiB, all powers of 1024)"#
            ]],
        );
        check(
            "1.2.3MB",
            expect![[
                r#""1.2.3MB" is not a byte size: write a size like 4096, "64MB" or "1.5 GiB" (units B, KB/KiB, MB/MiB, GB/GiB, TB/TiB, all powers of 1024)"#
            ]],
        );
        check(
            "20000000TiB",
            expect![[r#""20000000TiB" is too large a byte size"#]],
        );
        check(
            "99999999999999999999",
            expect![[r#""99999999999999999999" is too large a byte size"#]],
        );
    }

    #[test]
    fn the_compact_form_parses_back() {
        for bytes in [0, 1, 1000, 1024, 32256, 3 << 30, u64::MAX] {
            let b = ByteSize(bytes);
            assert_eq!(ByteSize::parse(&b.compact()), Ok(b));
        }
        assert_eq!(ByteSize(256 << 20).to_string(), "256 MiB");
        assert_eq!(ByteSize(32256).to_string(), "31.5 KiB");
        assert_eq!(ByteSize(100).to_string(), "100 B");
    }

    #[test]
    fn toml_takes_integers_and_strings() {
        #[derive(Deserialize, Serialize, PartialEq, Debug)]
        struct T {
            size: ByteSize,
        }
        let read = |text: &str| toml::from_str::<T>(text).map(|t| t.size.0);
        assert_eq!(read("size = 4096").ok(), Some(4096));
        assert_eq!(read("size = \"64MB\"").ok(), Some(64 << 20));
        assert!(read("size = -1").is_err());
        assert!(read("size = \"64 furlongs\"").is_err());
        let t = T {
            size: ByteSize(64 << 20),
        };
        assert_eq!(
            toml::to_string(&t).ok().as_deref(),
            Some("size = \"64MiB\"\n")
        );
    }
}
