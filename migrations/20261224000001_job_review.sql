-- QA without ground truth (issue 16): the verdict of a succeeded automatic job,
-- JSON {"needs_review": bool, "review_reasons": [...], "confidence": {...}};
-- NULL for scanner/manual jobs, unfinished jobs and jobs finished before this column.
ALTER TABLE jobs ADD COLUMN review TEXT;
