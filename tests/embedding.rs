//! The README's embedding example, as it stands there: the README's block is
//! `examples/embed.rs` (held equal here), and that program runs from a working directory that
//! is not the repository (as a crate that depends on this one would run it). Its own test
//! binary: it changes the process's working directory.

mod readme {
    include!("../examples/embed.rs");

    pub fn run() -> Result<(), cobevmoe::Error> {
        main()
    }
}

#[test]
fn the_readme_block_is_the_example_program() {
    let root = env!("CARGO_MANIFEST_DIR");
    let readme = std::fs::read_to_string(format!("{root}/README.md")).unwrap();
    let example = std::fs::read_to_string(format!("{root}/examples/embed.rs")).unwrap();
    let start = readme
        .find("## Embedding\n\n```rust\n")
        .expect("the README's Embedding block")
        + "## Embedding\n\n```rust\n".len();
    let block = &readme[start..start + readme[start..].find("```\n").unwrap()];
    // The file is the block after its two doc-comment lines.
    let program: String = example.splitn(3, '\n').nth(2).unwrap().to_string();
    assert_eq!(
        block, program,
        "README.md's Embedding block differs from examples/embed.rs"
    );
}

#[test]
fn the_readme_example_runs_from_any_working_directory() {
    std::env::set_current_dir(std::env::temp_dir()).unwrap();
    readme::run().unwrap();
}
