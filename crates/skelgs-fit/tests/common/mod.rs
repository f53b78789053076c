//! What the fit tests share.

/// A stand-in prior whose SDS gradient is the image itself (it pulls every SDS view
/// towards black) and which records what it was conditioned on and shown.
pub struct Darken {
    pub size: usize,
    pub conditioned: Vec<(skelgs_prior::InputKey, skelgs_prior::ViewAngles, usize)>,
    pub calls: Vec<(skelgs_prior::ViewAngles, skelgs_prior::InputKey)>,
    pub fail_at: Option<usize>,
}

impl Darken {
    pub fn new(size: usize) -> Darken {
        Darken {
            size,
            conditioned: Vec::new(),
            calls: Vec::new(),
            fail_at: None,
        }
    }
}

impl skelgs_prior::Guidance for Darken {
    fn image_size(&self) -> usize {
        self.size
    }

    fn is_conditioned(&self, input: skelgs_prior::InputKey) -> bool {
        self.conditioned.iter().any(|c| c.0 == input)
    }

    fn condition(
        &mut self,
        input: skelgs_prior::InputKey,
        angles: skelgs_prior::ViewAngles,
        rgb_u8: &[u8],
        width: usize,
        height: usize,
    ) -> Result<(), skelgs_prior::PriorError> {
        assert_eq!(rgb_u8.len(), 3 * width * height);
        self.conditioned.push((input, angles, width));
        Ok(())
    }

    fn sds(
        &mut self,
        rendered: &skelgs_prior::Image,
        camera: skelgs_prior::ViewAngles,
        input: skelgs_prior::InputKey,
        _progress: f32,
        _seed: u64,
    ) -> Result<skelgs_prior::SdsGradient, skelgs_prior::PriorError> {
        assert_eq!((rendered.width, rendered.height), (self.size, self.size));
        assert!(
            self.is_conditioned(input),
            "{input:?} was not conditioned on"
        );
        self.calls.push((camera, input));
        if Some(self.calls.len()) == self.fail_at {
            return Err(skelgs_prior::PriorError::Run("out of memory".into()));
        }
        Ok(skelgs_prior::SdsGradient {
            image: rendered.data.iter().map(|v| 1e3 * v).collect(),
            loss: 0.0,
            timestep: 500,
        })
    }
}
