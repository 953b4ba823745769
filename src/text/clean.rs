//! FastWAM's text cleaning (`HuggingfaceTokenizer(clean='whitespace')`):
//! `whitespace_clean(basic_clean(text))`, matched to Python's semantics.
//!
//! 1. `ftfy.fix_text`: FastWAM does not depend on ftfy and falls back to the identity, so this
//!    port does too.
//! 2. `html.unescape` twice (Python's HTML5 rules: named references with and without `;`,
//!    numeric references with the windows-1252 fix-ups), then `str.strip()`.
//! 3. `regex.sub(r'\s+', ' ', text)` (the `regex` package: `\s` = Unicode White_Space, which is
//!    Rust's `char::is_whitespace`), then `str.strip()` (`str.isspace`, which also counts
//!    U+001C–U+001F).

use super::charrefs::{INVALID_CHARREFS, INVALID_CODEPOINTS};

/// FastWAM's `clean='whitespace'` text cleaning.
pub fn clean_whitespace(text: &str) -> String {
    let text = html_unescape(&html_unescape(text));
    let text = py_strip(&text);
    let mut out = String::with_capacity(text.len());
    let mut in_space = false;
    for c in text.chars() {
        if c.is_whitespace() {
            if !in_space {
                out.push(' ');
            }
            in_space = true;
        } else {
            out.push(c);
            in_space = false;
        }
    }
    py_strip(&out).to_string()
}

/// Python's `str.isspace` for one character.
fn py_isspace(c: char) -> bool {
    c.is_whitespace() || ('\u{1c}'..='\u{1f}').contains(&c)
}

/// Python's `str.strip()` with no argument.
fn py_strip(s: &str) -> &str {
    s.trim_matches(py_isspace)
}

/// The replacement of the named reference `name` (without the `&`, with its `;` if any): the
/// WHATWG table of the `htmlize` crate, keyed by `&name`.
fn entity(name: &str) -> Option<&'static str> {
    let mut key = Vec::with_capacity(name.len() + 1);
    key.push(b'&');
    key.extend_from_slice(name.as_bytes());
    htmlize::ENTITIES
        .get(key.as_slice())
        .and_then(|v| std::str::from_utf8(v).ok())
}

/// Python's `html.unescape`.
pub fn html_unescape(s: &str) -> String {
    if !s.contains('&') {
        return s.to_string();
    }
    let mut out = String::with_capacity(s.len());
    let mut rest = s;
    while let Some(pos) = rest.find('&') {
        out.push_str(&rest[..pos]);
        let after = &rest[pos + 1..];
        match charref(after) {
            Some((replacement, consumed)) => {
                out.push_str(&replacement);
                rest = &after[consumed..];
            }
            None => {
                out.push('&');
                rest = after;
            }
        }
    }
    out.push_str(rest);
    out
}

/// Match Python's `&(#[0-9]+;?|#[xX][0-9a-fA-F]+;?|[^\t\n\f <&#;]{1,32};?)` at the start of
/// `s` (just after the `&`) and return the replacement and the bytes matched.
fn charref(s: &str) -> Option<(String, usize)> {
    let bytes = s.as_bytes();
    if bytes.first() == Some(&b'#') {
        let (radix, start) = match bytes.get(1) {
            Some(b'x') | Some(b'X') => (16, 2),
            _ => (10, 1),
        };
        let digits = s[start..]
            .bytes()
            .take_while(|b| {
                if radix == 16 {
                    b.is_ascii_hexdigit()
                } else {
                    b.is_ascii_digit()
                }
            })
            .count();
        if digits == 0 {
            // `&#x` with no hex digit: the named-reference branch cannot start with '#'.
            return None;
        }
        let mut end = start + digits;
        if bytes.get(end) == Some(&b';') {
            end += 1;
        }
        // Python ints do not overflow; anything past u32 is > 0x10FFFF anyway.
        let num = u32::from_str_radix(&s[start..start + digits], radix).unwrap_or(u32::MAX);
        let rep = if let Ok(i) = INVALID_CHARREFS.binary_search_by(|(k, _)| k.cmp(&num)) {
            INVALID_CHARREFS[i].1.to_string()
        } else if (0xD800..=0xDFFF).contains(&num) || num > 0x10FFFF {
            '\u{FFFD}'.to_string()
        } else if INVALID_CODEPOINTS.binary_search(&num).is_ok() {
            String::new()
        } else {
            char::from_u32(num).map(String::from).unwrap_or_default()
        };
        return Some((rep, end));
    }
    // Named: up to 32 characters outside [\t\n\f <&#;], then an optional ';'.
    let mut end = 0;
    for (n, c) in s.char_indices().take(32) {
        if matches!(c, '\t' | '\n' | '\u{c}' | ' ' | '<' | '&' | '#' | ';') {
            break;
        }
        end = n + c.len_utf8();
    }
    if end == 0 {
        return None;
    }
    if bytes.get(end) == Some(&b';') {
        end += 1;
    }
    let name = &s[..end];
    if let Some(rep) = entity(name) {
        return Some((rep.to_string(), end));
    }
    // The longest prefix (at least 2 characters) that is a name, the rest kept as text.
    let bounds: Vec<usize> = name.char_indices().map(|(i, _)| i).skip(2).collect();
    for &x in bounds.iter().rev() {
        if let Some(rep) = entity(&name[..x]) {
            return Some((format!("{rep}{}", &name[x..]), end));
        }
    }
    Some((format!("&{name}"), end))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tables_are_sorted_for_binary_search() {
        assert!(INVALID_CHARREFS.windows(2).all(|w| w[0].0 < w[1].0));
        assert!(INVALID_CODEPOINTS.windows(2).all(|w| w[0] < w[1]));
    }

    /// htmlize's named-reference table is Python's `html.entities.html5`: the same 2231 names
    /// (106 legacy ones without `;`), multi-codepoint replacements included.
    #[test]
    fn named_references_are_pythons_table() {
        assert_eq!(htmlize::ENTITIES.len(), 2231);
        let bare = htmlize::ENTITIES
            .keys()
            .filter(|k| !k.ends_with(b";"))
            .count();
        assert_eq!(bare, 106);
        assert_eq!(entity("AElig"), Some("\u{c6}"));
        assert_eq!(entity("amp"), Some("&"));
        assert_eq!(entity("NotNestedGreaterGreater;"), Some("\u{2aa2}\u{338}"));
        assert_eq!(entity("nosuch;"), None);
        // the legacy longest-prefix rule and the numeric fix-ups, as Python gives them
        assert_eq!(
            html_unescape("&notit; &ampx &#x80; &#1; &#xD800;"),
            "\u{ac}it; &x \u{20ac}  \u{fffd}"
        );
    }

    #[test]
    fn fixture_messy_prompt() {
        let raw = "A video: \u{20}\u{20} Kindly\tpick up the black bowl &amp; then\n place it,  thanks!  ~ ";
        assert_eq!(
            clean_whitespace(raw),
            "A video: Kindly pick up the black bowl & then place it, thanks! ~"
        );
    }

    #[test]
    fn unescape_is_applied_twice() {
        assert_eq!(clean_whitespace("a &amp;amp; b"), "a & b");
        assert_eq!(html_unescape("&amp;amp;"), "&amp;");
    }
}
