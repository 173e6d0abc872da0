//! Where a TOML error is: turns a deserialisation error into a
//! [`JobError`] naming the dotted field path (`path.keys[2].eye`) and the
//! line and column.
//!
//! Invariants:
//! - text that is not TOML at all is [`JobError::Toml`] with the parser's
//!   own message; any other error names the innermost key or value whose
//!   span holds the error's span;
//! - nothing here panics on any text or span (offsets are clamped to char
//!   boundaries).

use super::JobError;

/// Turns a deserialisation error into a [`JobError`]: text that is not TOML
/// at all is [`JobError::Toml`]; otherwise the error is about the spec's
/// shape and is reported against the field its span points into.
pub(super) fn shape_error(text: &str, e: &toml::de::Error) -> JobError {
    let Ok(doc) = toml::de::DeTable::parse(text) else {
        return JobError::Toml(e.to_string().trim_end().to_string());
    };
    let mut reason = e.message().trim_end().to_string();
    let located = e
        .span()
        .and_then(|span| Some((field_at(doc.get_ref(), &span)?, span)));
    let field = match located {
        Some((path, span)) => {
            let (line, column) = line_column(text, span.start);
            reason.push_str(&format!(" (line {line}, column {column})"));
            path.join(".")
        }
        // The whole document: a missing top-level table.
        None => "job spec".to_string(),
    };
    JobError::Invalid { field, reason }
}

/// The dotted key path of the innermost key or value whose span holds
/// `span` whole.
fn field_at(table: &toml::de::DeTable<'_>, span: &std::ops::Range<usize>) -> Option<Vec<String>> {
    let holds = |s: std::ops::Range<usize>| s.start <= span.start && span.end <= s.end;
    for (key, value) in table {
        let name = key.get_ref().to_string();
        if holds(key.span()) {
            return Some(vec![name]);
        }
        if let Some(mut inner) = value_field_at(value.get_ref(), span) {
            if let Some(first) = inner.first_mut()
                && first.starts_with('[')
            {
                // An array index joins its key: `keys[2]`.
                let index = std::mem::take(first);
                inner[0] = format!("{name}{index}");
            } else {
                inner.insert(0, name);
            }
            return Some(inner);
        }
        if holds(value.span()) {
            return Some(vec![name]);
        }
    }
    None
}

fn value_field_at(
    value: &toml::de::DeValue<'_>,
    span: &std::ops::Range<usize>,
) -> Option<Vec<String>> {
    match value {
        toml::de::DeValue::Table(table) => field_at(table, span),
        toml::de::DeValue::Array(items) => {
            for (i, item) in items.iter().enumerate() {
                let s = item.span();
                let inner = value_field_at(item.get_ref(), span);
                if inner.is_some() || (s.start <= span.start && span.end <= s.end) {
                    let mut path = inner.unwrap_or_default();
                    match path.first_mut() {
                        Some(first) if first.starts_with('[') => {
                            *first = format!("[{i}]{first}");
                        }
                        _ => path.insert(0, format!("[{i}]")),
                    }
                    return Some(path);
                }
            }
            None
        }
        _ => None,
    }
}

/// 1-based line and column (in characters) of a byte offset.
fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let mut offset = offset.min(text.len());
    while !text.is_char_boundary(offset) {
        offset -= 1;
    }
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let column = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, column)
}
