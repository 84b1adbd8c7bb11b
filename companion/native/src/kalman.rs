//! The estimator's prediction sub-step and measurement update (companion/law/estimator.py): not ported yet.
