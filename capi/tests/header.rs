//! `include/cobevmoe.h` is hand-written: this holds it to `capi/src/lib.rs` both ways. Every
//! function the header declares is exported with the same parameter count and every exported
//! function is declared; every `#define CBM_*` constant has a Rust constant of the same value
//! and the other way round; every exported function that can fail runs inside `guard`.

use std::collections::BTreeMap;

fn read(rel: &str) -> String {
    let path = format!("{}/{rel}", env!("CARGO_MANIFEST_DIR"));
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"))
}

/// Text without C comments.
fn strip_c_comments(s: &str) -> String {
    let mut out = String::new();
    let mut rest = s;
    while let Some(i) = rest.find("/*") {
        out.push_str(&rest[..i]);
        let end = rest[i..].find("*/").expect("an unclosed comment") + i + 2;
        rest = &rest[end..];
    }
    out.push_str(rest);
    out.lines()
        .map(|l| l.split("//").next().unwrap())
        .collect::<Vec<_>>()
        .join("\n")
}

/// Parameters in a parenthesised list: top-level commas, `void` or nothing for none.
fn count_params(list: &str) -> usize {
    let list = list.trim();
    if list.is_empty() || list == "void" {
        return 0;
    }
    let mut depth = 0i32;
    let mut n = 1;
    for ch in list.chars() {
        match ch {
            '(' | '<' | '[' => depth += 1,
            ')' | '>' | ']' => depth -= 1,
            ',' if depth == 0 => n += 1,
            _ => {}
        }
    }
    // A trailing comma (rustfmt's multi-line lists) is not a parameter.
    if list.ends_with(',') {
        n -= 1;
    }
    n
}

/// `name(params)` of each prototype: every statement outside the preprocessor that has a
/// parameter list (the header declares no function pointers).
fn header_functions(h: &str) -> BTreeMap<String, usize> {
    let body: String = strip_c_comments(h)
        .lines()
        .filter(|l| !l.trim_start().starts_with('#'))
        .collect::<Vec<_>>()
        .join("\n");
    let mut out = BTreeMap::new();
    for stmt in body.split(';') {
        let Some(open) = stmt.find('(') else { continue };
        let name = stmt[..open]
            .trim_end()
            .rsplit(|c: char| !(c.is_alphanumeric() || c == '_'))
            .next()
            .unwrap()
            .to_string();
        let close = stmt.rfind(')').expect("a closed parameter list");
        assert!(
            name.starts_with("cbm_"),
            "a prototype not named cbm_*: {stmt:?}"
        );
        let prev = out.insert(name.clone(), count_params(&stmt[open + 1..close]));
        assert!(prev.is_none(), "{name} declared twice");
    }
    out
}

/// `#[no_mangle] pub [unsafe] extern "C" fn name(params)` of the Rust side, with its body's
/// first statement.
fn rust_functions(src: &str) -> BTreeMap<String, (usize, String)> {
    let mut out = BTreeMap::new();
    for chunk in src.split("#[no_mangle]").skip(1) {
        let at = chunk
            .find("extern \"C\" fn ")
            .expect("an extern \"C\" fn after #[no_mangle]");
        let rest = &chunk[at + "extern \"C\" fn ".len()..];
        let open = rest.find('(').unwrap();
        let name = rest[..open].trim().to_string();
        let mut depth = 0;
        let mut close = open;
        for (i, ch) in rest.char_indices().skip(open) {
            match ch {
                '(' => depth += 1,
                ')' => {
                    depth -= 1;
                    if depth == 0 {
                        close = i;
                        break;
                    }
                }
                _ => {}
            }
        }
        let body_start = rest[close..].find('{').unwrap() + close + 1;
        let first = rest[body_start..]
            .trim_start()
            .lines()
            .next()
            .unwrap()
            .to_string();
        let prev = out.insert(name.clone(), (count_params(&rest[open + 1..close]), first));
        assert!(prev.is_none(), "{name} exported twice");
    }
    out
}

fn header_constants(h: &str) -> BTreeMap<String, i64> {
    strip_c_comments(h)
        .lines()
        .filter_map(|l| {
            let mut w = l.split_whitespace();
            (w.next()? == "#define").then_some(())?;
            let name = w.next()?;
            let value = w.next()?.parse().ok()?;
            name.starts_with("CBM_").then(|| (name.to_string(), value))
        })
        .collect()
}

fn rust_constants(src: &str) -> BTreeMap<String, i64> {
    src.lines()
        .filter_map(|l| {
            let l = l.trim().strip_prefix("pub const ")?;
            let (name, rest) = l.split_once(':')?;
            let value = rest.split_once('=')?.1.trim().trim_end_matches(';');
            name.starts_with("CBM_").then_some(())?;
            // A value the library takes from the main crate is checked against it in its test.
            let value = match value.parse() {
                Ok(v) => v,
                Err(_) if value == "cobevmoe::message::DEFAULT_MAX_AGE_US" => {
                    cobevmoe::message::DEFAULT_MAX_AGE_US
                }
                Err(_) => panic!("{name}: a value this test cannot read: {value}"),
            };
            Some((name.to_string(), value))
        })
        .collect()
}

#[test]
fn the_header_declares_exactly_the_exported_functions() {
    let header = header_functions(&read("../include/cobevmoe.h"));
    let rust = rust_functions(&read("src/lib.rs"));
    assert!(header.len() >= 15, "the parser found {header:?}");
    for (name, n) in &header {
        match rust.get(name) {
            None => panic!(
                "include/cobevmoe.h declares {name}, capi/src/lib.rs exports no such function"
            ),
            Some((m, _)) => assert_eq!(
                n, m,
                "{name}: {n} parameters in the header, {m} in capi/src/lib.rs"
            ),
        }
    }
    for name in rust.keys() {
        assert!(
            header.contains_key(name),
            "capi/src/lib.rs exports {name}, include/cobevmoe.h does not declare it"
        );
    }
}

#[test]
fn every_exported_function_runs_inside_the_panic_guard() {
    // The two that only return a value of their own need none.
    for (name, (_, first)) in rust_functions(&read("src/lib.rs")) {
        if name == "cbm_abi_version" || name == "cbm_last_error" {
            continue;
        }
        assert!(
            first.starts_with("guard(|| {"),
            "{name} does not begin with guard(|| {{ ... }}): {first:?}"
        );
    }
}

#[test]
fn the_header_constants_are_the_rust_constants() {
    let header = header_constants(&read("../include/cobevmoe.h"));
    let rust = rust_constants(&read("src/lib.rs"));
    assert!(header.len() >= 20, "the parser found {header:?}");
    assert_eq!(
        header, rust,
        "#define CBM_* in include/cobevmoe.h against pub const CBM_* in capi/src/lib.rs"
    );
    assert_eq!(
        header["CBM_ABI_VERSION"],
        cobevmoe_c::cbm_abi_version() as i64
    );
}

#[test]
fn the_parser_sees_a_changed_prototype() {
    // The check itself: one parameter dropped from a prototype is a different count.
    let h = "cbm_status cbm_a(const char *x, int y);\nvoid cbm_b(void);\n";
    let f = header_functions(h);
    assert_eq!(f["cbm_a"], 2);
    assert_eq!(f["cbm_b"], 0);
    let r = rust_functions("#[no_mangle]\npub extern \"C\" fn cbm_a(\n    x: *const u8,\n    y: i32,\n) -> i32 {\n    guard(|| {\n");
    assert_eq!(r["cbm_a"].0, 2);
    assert_eq!(r["cbm_a"].1, "guard(|| {");
}
