//! Why settings were refused: the one error type of every config's `validate`.

/// Settings that cannot be used (a run, PPO, controller, service or tenant config): each
/// problem names its key and says why. Shown as the problems joined by `; `.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{}", .problems.join("; "))]
pub struct InvalidSettings {
    /// What is wrong, one entry per key.
    pub problems: Vec<String>,
}

impl InvalidSettings {
    /// One problem.
    pub fn one(problem: impl Into<String>) -> Self {
        InvalidSettings { problems: vec![problem.into()] }
    }

    /// `Ok` when `problems` is empty, else the error holding them.
    pub fn check(problems: Vec<String>) -> Result<(), Self> {
        if problems.is_empty() {
            Ok(())
        } else {
            Err(InvalidSettings { problems })
        }
    }

    /// The same problems, said of `place` (a file, a config section): `place: problem`.
    pub fn within(self, place: impl std::fmt::Display) -> Self {
        InvalidSettings { problems: self.problems.into_iter().map(|p| format!("{place}: {p}")).collect() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn problems_are_joined_and_placed() {
        assert_eq!(InvalidSettings::check(Vec::new()), Ok(()));
        let e = InvalidSettings::check(vec!["a must be 1".into(), "b must be 2".into()]).unwrap_err();
        assert_eq!(e.to_string(), "a must be 1; b must be 2");
        assert_eq!(InvalidSettings::one("x is 0").within("[ppo]").to_string(), "[ppo]: x is 0");
    }
}
