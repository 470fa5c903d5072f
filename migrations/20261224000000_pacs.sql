-- PACS integration (issue 17). A study pulled from a PACS exists as an import
-- before its volume does: `study_imports` holds the state the API shows
-- (importing → ready | failed). The `studies` row with the same id appears
-- when the import is ready, so jobs and every existing query see only
-- decoded, validated studies.
CREATE TABLE study_imports (
    id                  TEXT PRIMARY KEY,          -- the study id (UUIDv7)
    modality            TEXT NOT NULL CHECK (modality IN ('CT', 'NM')),
    pacs                TEXT NOT NULL,             -- configured server name
    study_instance_uid  TEXT NOT NULL,
    series_instance_uid TEXT NOT NULL,
    state               TEXT NOT NULL CHECK (state IN ('importing', 'ready', 'failed')),
    attempts            INTEGER NOT NULL DEFAULT 0,
    error               TEXT,                      -- JSON problem object when failed
    created_at          INTEGER NOT NULL,
    updated_at          INTEGER NOT NULL
);
CREATE INDEX study_imports_state ON study_imports (state);

-- The DICOM instances a study was built from (pulled, received by STOW-RS or
-- uploaded), for QIDO-RS on cardiofuse and STOW duplicate detection.
CREATE TABLE dicom_instances (
    sop_instance_uid    TEXT NOT NULL,
    study_id            TEXT NOT NULL REFERENCES studies (id) ON DELETE CASCADE,
    study_instance_uid  TEXT NOT NULL,
    series_instance_uid TEXT NOT NULL,
    sop_class_uid       TEXT NOT NULL,
    modality            TEXT NOT NULL,
    instance_number     INTEGER,
    number_of_frames    INTEGER NOT NULL DEFAULT 1,
    PRIMARY KEY (study_id, sop_instance_uid)   -- one instance may feed several studies (a re-pull)
);
CREATE INDEX dicom_instances_sop ON dicom_instances (sop_instance_uid);
CREATE INDEX dicom_instances_study ON dicom_instances (study_instance_uid, series_instance_uid);

-- Delivery of a job's DICOM artifacts to a PACS (a job's `deliver` option).
-- Separate from the job's state: a failed delivery never changes a
-- succeeded job or its artifacts.
CREATE TABLE job_deliveries (
    job_id     TEXT PRIMARY KEY REFERENCES jobs (id) ON DELETE CASCADE,
    pacs       TEXT NOT NULL,
    state      TEXT NOT NULL CHECK (state IN ('pending', 'delivering', 'delivered', 'failed')),
    attempts   INTEGER NOT NULL DEFAULT 0,
    instances  INTEGER NOT NULL DEFAULT 0,
    error      TEXT,                               -- JSON problem object when failed
    updated_at INTEGER NOT NULL
);
CREATE INDEX job_deliveries_state ON job_deliveries (state);
