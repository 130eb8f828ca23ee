//! Whether two paths are the same file or one folder holds another, links resolved: what an output is checked
//! against before it is written, so that no command writes over one of its own inputs.

use std::path::{Component, Path, PathBuf};

/// `path` made absolute with links resolved as far as it exists; the part that does not exist yet is appended
/// as written (`.` dropped, `..` taken off the resolved part).
pub fn resolve(path: &Path) -> PathBuf {
    let absolute = if path.is_absolute() {
        path.to_path_buf()
    } else {
        std::env::current_dir()
            .map(|d| d.join(path))
            .unwrap_or_else(|_| path.to_path_buf())
    };
    let mut existing = absolute.as_path();
    let mut rest = Vec::new();
    loop {
        if let Ok(resolved) = std::fs::canonicalize(existing) {
            let mut out = resolved;
            for part in rest.iter().rev() {
                match part {
                    Component::ParentDir => {
                        out.pop();
                    }
                    Component::CurDir => {}
                    other => out.push(other.as_os_str()),
                }
            }
            return out;
        }
        match (existing.parent(), existing.components().next_back()) {
            (Some(parent), Some(last)) => {
                rest.push(last);
                existing = parent;
            }
            _ => return absolute,
        }
    }
}

/// True when `a` and `b` are the same existing file: the same path after resolving links, or (Unix) the same
/// inode, which also catches hard links.
pub fn same_file(a: &Path, b: &Path) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        if let (Ok(x), Ok(y)) = (std::fs::metadata(a), std::fs::metadata(b)) {
            return x.dev() == y.dev() && x.ino() == y.ino();
        }
    }
    a.exists() && b.exists() && resolve(a) == resolve(b)
}

/// True when folder `outer` is `inner` or holds it at any depth, links resolved (either may not exist yet).
pub fn contains(outer: &Path, inner: &Path) -> bool {
    resolve(inner).starts_with(resolve(outer))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_file_sees_through_links_and_relative_names() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a.mp4");
        std::fs::write(&a, b"x").unwrap();
        let other = dir.path().join("b.mp4");
        std::fs::write(&other, b"x").unwrap();
        assert!(same_file(&a, &dir.path().join(".").join("a.mp4")));
        assert!(!same_file(&a, &other));
        assert!(!same_file(&a, &dir.path().join("missing.mp4")));
        #[cfg(unix)]
        {
            let soft = dir.path().join("soft.mp4");
            std::os::unix::fs::symlink(&a, &soft).unwrap();
            assert!(same_file(&soft, &a));
            let hard = dir.path().join("hard.mp4");
            std::fs::hard_link(&a, &hard).unwrap();
            assert!(same_file(&hard, &a));
        }
    }

    #[test]
    fn contains_is_the_folder_or_an_ancestor() {
        let dir = tempfile::tempdir().unwrap();
        let frames = dir.path().join("seq/img");
        std::fs::create_dir_all(&frames).unwrap();
        assert!(contains(&frames, &frames));
        assert!(contains(&dir.path().join("seq/img/"), &frames));
        assert!(contains(&dir.path().join("seq"), &frames));
        assert!(contains(&dir.path().join("seq/x/.."), &frames));
        assert!(!contains(&dir.path().join("seq/img/render"), &frames));
        assert!(!contains(&dir.path().join("seq/im"), &frames));
        #[cfg(unix)]
        {
            let link = dir.path().join("link");
            std::os::unix::fs::symlink(dir.path().join("seq"), &link).unwrap();
            assert!(contains(&link.join("img"), &frames));
        }
    }
}
